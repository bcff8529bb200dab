"""Where a simulated node is at any time: standing, walking lines and loops, turning.

Every trajectory is a pure function of time, vectorised over any number of instants::

    x_mm, y_mm, heading_deg = trajectory.pose(t_s)      # t_s: (n,) float64 seconds

Room frame, mm; ``heading_deg`` is the room bearing of the X2's 0 degree mark
(``lidar_ips.core.x2``). The emulator samples the pose at each X2 sample's own time, so
motion within a revolution is real; the same function is the ground truth for scoring.

Text syntax (``parse_path``), ``KIND[:POINTS][;OPTION...]``:

* ``static`` (the node's initial position), ``static:M`` (a calibration point of the
  site), ``static:2600,3000`` (coordinates, mm);
* ``line:N,L`` walk N -> L at the speed, then stand still at L; more points make a
  polyline (``line:N,L,N`` walks there and back), stopping at each vertex;
* ``loop:N,L,G,H`` visit the points in order and back to the first, dwelling at each,
  forever;
* ``turn`` / ``turn:M`` / ``turn:X,Y`` rotate on the spot.

A point is a calibration-point id or two numbers ``X,Y``. Options: ``speed=MM_S``,
``accel=MM_S2`` (``inf``: speed changes instantly, the default), ``dwell=S`` (per vertex;
loops default 3 s, accuracy.md section 5 calibration walk), ``wait=S`` (stand at the first
point before leaving), ``heading=DEG``, ``rate=DEG_S`` (turn, CCW positive, default 45),
``gait`` (walking gait, accuracy.md section 3: +-7 % speed at 1.8 Hz, +-10 mm lateral sway
at 0.9 Hz).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lidar_ips.core.site import Site
from lidar_ips.errors import SceneError

F64 = npt.NDArray[np.float64]
Pose = tuple[F64, F64, F64]

DEFAULT_SPEED_MM_S = 1400.0
"""Walking speed of the paper's dynamic tests and accuracy.md section 3 (1.4 m/s)."""
DEFAULT_LOOP_DWELL_S = 3.0
"""accuracy.md section 5: 3 s dwells on the floor marks of the calibration walk."""
DEFAULT_TURN_RATE_DEG_S = 45.0


@dataclass(frozen=True)
class Gait:
    """Periodic walking motion on top of the path (accuracy.md section 3, "walking gait").

    Speed ``v (1 + a sin(2 pi f_step t))`` is integrated as an along-track offset
    ``-a v(t) cos(2 pi f_step t) / (2 pi f_step)`` (exact at constant speed) and a lateral
    sway ``sway_mm (v(t) / v_max) sin(2 pi f_sway t)``; both vanish when standing.
    """

    speed_amplitude: float = 0.07
    step_hz: float = 1.8
    sway_mm: float = 10.0
    sway_hz: float = 0.9


class Trajectory(ABC):
    """A node's true pose as a function of time (see the module docstring)."""

    description: str = ""

    @abstractmethod
    def pose(self, t_s: npt.ArrayLike) -> Pose:
        """(x_mm, y_mm, heading_deg), each shaped like ``t_s`` flattened to (n,)."""

    @property
    def motion_end_s(self) -> float:
        """Time after which the pose no longer changes (``inf`` for loops and turns)."""
        return 0.0

    def pose_at(self, t_s: float) -> tuple[float, float, float]:
        x, y, h = self.pose(np.array([t_s]))
        return float(x[0]), float(y[0]), float(h[0])


@dataclass(frozen=True)
class Static(Trajectory):
    x: float
    y: float
    heading_deg: float
    description: str = "static"

    def pose(self, t_s: npt.ArrayLike) -> Pose:
        n = np.asarray(t_s, dtype=np.float64).reshape(-1).size
        return np.full(n, self.x), np.full(n, self.y), np.full(n, self.heading_deg)


@dataclass(frozen=True)
class Turn(Trajectory):
    """Rotation on the spot: ``heading = heading0 + rate t`` (CCW positive)."""

    x: float
    y: float
    heading_deg: float
    rate_deg_s: float
    description: str = "turn"

    def pose(self, t_s: npt.ArrayLike) -> Pose:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        h = np.mod(self.heading_deg + self.rate_deg_s * t, 360.0)
        return np.full(t.size, self.x), np.full(t.size, self.y), h

    @property
    def motion_end_s(self) -> float:
        return math.inf if self.rate_deg_s != 0 else 0.0


class Path(Trajectory):
    """Straight moves between points, each from standstill to standstill, with dwells.

    A move of length ``L`` follows a trapezoidal speed profile (acceleration ``a``,
    top speed ``v``; a triangle when ``L < v^2 / a``; constant speed when ``a`` is inf).
    ``periodic``: the schedule repeats (loops); otherwise the node stands at the last point.
    """

    def __init__(
        self,
        points: Sequence[tuple[float, float]],
        *,
        speed_mm_s: float,
        heading_deg: float,
        accel_mm_s2: float = math.inf,
        dwell_s: float = 0.0,
        wait_s: float = 0.0,
        periodic: bool = False,
        gait: Gait | None = None,
        description: str = "path",
    ) -> None:
        if len(points) < 2:
            raise SceneError("a path needs at least two points")
        if not (speed_mm_s > 0 and math.isfinite(speed_mm_s)):
            raise SceneError(f"speed must be a positive number of mm/s, got {speed_mm_s}")
        if not accel_mm_s2 > 0:
            raise SceneError(f"accel must be > 0 mm/s^2 (or inf), got {accel_mm_s2}")
        if dwell_s < 0 or wait_s < 0:
            raise SceneError("dwell and wait must be >= 0 s")
        pts = [(float(x), float(y)) for x, y in points]
        if periodic:
            pts = [*pts, pts[0]]
        self.points = pts
        self.speed_mm_s = float(speed_mm_s)
        self.accel_mm_s2 = float(accel_mm_s2)
        self.heading_deg = float(heading_deg)
        self.periodic = periodic
        self.gait = gait
        self.description = description

        # Phases: a dwell (stand) or a move. Arrays per phase for vectorised lookup.
        t0: list[float] = []
        dur: list[float] = []
        start: list[tuple[float, float]] = []
        end: list[tuple[float, float]] = []
        vpk: list[float] = []
        ta: list[float] = []
        t_now = 0.0

        def stand(p: tuple[float, float], seconds: float) -> None:
            nonlocal t_now
            if seconds > 0:
                t0.append(t_now)
                dur.append(seconds)
                start.append(p)
                end.append(p)
                vpk.append(0.0)
                ta.append(0.0)
                t_now += seconds

        if periodic:
            stand(pts[0], dwell_s)  # each lap starts with the dwell at the first point
        for i in range(len(pts) - 1):
            p, q = pts[i], pts[i + 1]
            length = math.hypot(q[0] - p[0], q[1] - p[1])
            if length > 0:
                v, a = self.speed_mm_s, self.accel_mm_s2
                if math.isinf(a):
                    t_acc, v_peak, total = 0.0, v, length / v
                elif length >= v * v / a:
                    t_acc, v_peak = v / a, v
                    total = 2 * t_acc + (length - v * v / a) / v
                else:
                    v_peak = math.sqrt(a * length)
                    t_acc = v_peak / a
                    total = 2 * t_acc
                t0.append(t_now)
                dur.append(total)
                start.append(p)
                end.append(q)
                vpk.append(v_peak)
                ta.append(t_acc)
                t_now += total
            if i + 1 < len(pts) - 1:
                stand(q, dwell_s)
        if periodic and t_now <= 0:
            raise SceneError("a loop needs points that are apart or a dwell > 0")
        if not t0:  # every point identical: stand
            stand(pts[0], 1.0)
        self._t0 = np.array(t0)
        self._dur = np.array(dur)
        self._start = np.array(start).reshape(-1, 2)
        self._end = np.array(end).reshape(-1, 2)
        self._vpk = np.array(vpk)
        self._ta = np.array(ta)
        self.schedule_s = t_now
        self.wait_s = float(wait_s)

    @property
    def motion_end_s(self) -> float:
        return math.inf if self.periodic else self.wait_s + self.schedule_s

    def pose(self, t_s: npt.ArrayLike) -> Pose:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        tl = np.maximum(t - self.wait_s, 0.0)
        if self.periodic:
            tl = np.mod(tl, self.schedule_s)
        j = np.clip(np.searchsorted(self._t0, tl, side="right") - 1, 0, self._t0.size - 1)
        dur = self._dur[j]
        tau = np.clip(tl - self._t0[j], 0.0, dur)
        p = self._start[j]
        d = self._end[j] - p
        length = np.hypot(d[:, 0], d[:, 1])
        u = d / np.where(length > 0, length, 1.0)[:, None]
        vp = self._vpk[j]
        ta = self._ta[j]
        a = np.where(ta > 0, vp / np.where(ta > 0, ta, 1.0), 0.0)
        # Trapezoid: accelerate for ta, cruise, decelerate for ta (ta = 0: constant speed).
        tail = dur - tau
        in_acc = tau < ta
        in_dec = tail < ta
        s = np.where(
            in_acc,
            0.5 * a * tau * tau,
            np.where(in_dec, length - 0.5 * a * tail * tail, 0.5 * a * ta * ta + vp * (tau - ta)),
        )
        v = np.where(in_acc, a * tau, np.where(in_dec, a * tail, vp))
        moving = (length > 0) & (tau < dur) & (t >= self.wait_s)
        v = np.where(moving, v, 0.0)
        s = np.where(length > 0, np.clip(s, 0.0, length), 0.0)
        x = p[:, 0] + s * u[:, 0]
        y = p[:, 1] + s * u[:, 1]
        if self.gait is not None:
            g = self.gait
            w_step = 2 * math.pi * g.step_hz
            along = -g.speed_amplitude * v * np.cos(w_step * t) / w_step
            side = g.sway_mm * (v / self.speed_mm_s) * np.sin(2 * math.pi * g.sway_hz * t)
            x = x + along * u[:, 0] - side * u[:, 1]
            y = y + along * u[:, 1] + side * u[:, 0]
        return x, y, np.full(t.size, self.heading_deg)


# --------------------------------------------------------------------------- parsing

_KINDS = ("static", "line", "loop", "turn")
_VALUE_OPTIONS = ("speed", "accel", "dwell", "wait", "heading", "rate")


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SceneError(f"{what}: {text!r} is not a number") from None
    if math.isnan(value):
        raise SceneError(f"{what}: NaN is not allowed")
    return value


def _points(tokens: list[str], site: Site, kind: str) -> list[tuple[float, float]]:
    """Resolve point tokens: calibration ids, or pairs of numbers ``X,Y``."""
    ids = {p.id: (p.x, p.y) for p in site.calibration_points}
    out: list[tuple[float, float]] = []
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if tok in ids:
            out.append(ids[tok])
            i += 1
            continue
        try:
            x = float(tok)
        except ValueError:
            known = ", ".join(sorted(ids)) or "none"
            raise SceneError(
                f"{kind}: unknown point {tok!r} (calibration points of site "
                f"{site.name!r}: {known}; or give coordinates X,Y in mm)"
            ) from None
        if i + 1 >= len(tokens):
            raise SceneError(f"{kind}: coordinate {tok!r} has no Y value (write X,Y)")
        y = _number(tokens[i + 1], f"{kind}: Y coordinate after {tok}")
        if not (math.isfinite(x) and math.isfinite(y)):
            raise SceneError(f"{kind}: coordinates must be finite, got {tok},{tokens[i + 1]}")
        out.append((x, y))
        i += 2
    return out


def parse_path(
    text: str,
    site: Site,
    *,
    node_id: str | None = None,
    speed_mm_s: float = DEFAULT_SPEED_MM_S,
    gait: bool = False,
    heading_deg: float | None = None,
) -> Trajectory:
    """A trajectory from its text form (module docstring); ``SceneError`` on bad input.

    Points are looked up in ``site.calibration_points`` (pass the scene's *true* site to
    stand on the real floor marks). The heading and the default position come from the
    node ``node_id`` (the site's first node when None); ``speed_mm_s`` / ``gait`` /
    ``heading_deg`` are defaults that options in ``text`` override.
    """
    raw = text.strip()
    if not raw:
        raise SceneError(f"empty path; use one of {', '.join(_KINDS)} (e.g. static:M)")
    head, *option_texts = raw.split(";")
    kind, sep, point_text = head.partition(":")
    kind = kind.strip().lower()
    if kind not in _KINDS:
        raise SceneError(f"unknown path kind {kind!r} in {raw!r}; use one of {', '.join(_KINDS)}")
    tokens = [t.strip() for t in point_text.split(",")] if sep else []
    if sep and (not point_text.strip() or any(not t for t in tokens)):
        raise SceneError(f"{kind}: empty point in {point_text!r}")

    opts: dict[str, float] = {}
    use_gait = gait
    for opt in option_texts:
        o = opt.strip()
        if not o:
            continue
        if o == "gait":
            use_gait = True
            continue
        if o in ("nogait", "gait=0", "gait=off"):
            use_gait = False
            continue
        key, eq, value = o.partition("=")
        key = key.strip().lower()
        if not eq or key not in _VALUE_OPTIONS:
            raise SceneError(
                f"unknown path option {o!r}; options: gait, "
                + ", ".join(f"{k}=VALUE" for k in _VALUE_OPTIONS)
            )
        opts[key] = _number(value.strip(), f"option {key}")

    node = None
    if site.nodes:
        if node_id is None:
            node = site.nodes[0]
        else:
            matches = [n for n in site.nodes if n.id == node_id]
            if not matches:
                known = ", ".join(n.id for n in site.nodes)
                raise SceneError(f"site {site.name!r} has no node {node_id!r} (nodes: {known})")
            node = matches[0]
    elif node_id is not None:
        raise SceneError(f"site {site.name!r} has no nodes (asked for {node_id!r})")
    heading = opts.get("heading", heading_deg)
    if heading is None:
        heading = node.heading_deg if node is not None and node.heading_deg is not None else 0.0
    if not math.isfinite(heading):
        raise SceneError(f"heading must be finite, got {heading}")

    points = _points(tokens, site, kind)
    if kind in ("static", "turn"):
        if len(points) > 1:
            raise SceneError(f"{kind} takes one point, got {len(points)}")
        if points:
            px, py = points[0]
        elif node is not None and node.initial is not None:
            px, py = node.initial.x, node.initial.y
        else:
            raise SceneError(f"{kind}: give a point ({kind}:ID or {kind}:X,Y); no node start")
        if kind == "static":
            return Static(px, py, heading, description=raw)
        rate = opts.get("rate", DEFAULT_TURN_RATE_DEG_S)
        if not math.isfinite(rate):
            raise SceneError(f"turn rate must be finite, got {rate}")
        return Turn(px, py, heading, rate, description=raw)

    if len(points) < 2:
        raise SceneError(f"{kind} needs at least two points, got {len(points)} in {raw!r}")
    speed = opts.get("speed", speed_mm_s)
    accel = opts.get("accel", math.inf)
    dwell = opts.get("dwell", DEFAULT_LOOP_DWELL_S if kind == "loop" else 0.0)
    wait = opts.get("wait", 0.0)
    return Path(
        points,
        speed_mm_s=speed,
        heading_deg=heading,
        accel_mm_s2=accel,
        dwell_s=dwell,
        wait_s=wait,
        periodic=kind == "loop",
        gait=Gait() if use_gait else None,
        description=raw,
    )
