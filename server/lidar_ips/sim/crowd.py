"""People walking through the room: moving occluders for the simulator's X2.

A facility has people in it. A person is a body about 400 mm wide at the height of the X2's
scan plane, walking at 1-1.5 m/s; every beam that crosses the body returns from it, shorter
than the wall or target behind, over an arc of the body's width (at 2 m, 11 degrees: 30-ish
beams of a 6 Hz X2). That hides a reference for as long as the person stands in its line of
sight, which is what the engine must survive (issue 19: "people walk through the beams").

Model (room frame, mm, s): a person is a vertical cylinder of radius ``radius_mm`` (200:
400 mm wide) whose axis walks a polyline of *legs* at constant speed, each leg from one
random point of the room to another (a passer-by crossing the room, then turning to the next
destination), without pausing. The points are drawn inside the room's outline box, at least
``margin_mm`` from its walls, so a body never overlaps a wall; a person may cross the node's
own path (a real one steps around; the scan would show the same arc). Each person is drawn
from its own child stream of the crowd seed, so adding a person never moves the others.

The emulator (:mod:`lidar_ips.sim.x2_emulator`) intersects every beam, at its own sample
time, with every body at that time (:meth:`Crowd.hit_distance`); the nearer of the body and
the scene's surface is the return. A return from a body carries the scene's range noise but
no surface bias (cloth is matte and uneven, which the noise law already covers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lidar_ips.errors import SceneError

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

BODY_WIDTH_MM = 400.0
"""A person's width at the scan plane (shoulders and arms at ~20-30 cm above the floor are
narrower; hips and a swinging arm at X2 height on a cart are about this)."""
SPEED_MM_S = (1000.0, 1500.0)
"""Walking speeds of passers-by, drawn uniformly per leg."""


@dataclass(frozen=True)
class Person:
    """One person: the times (s) their axis reaches each waypoint (mm, room frame).

    ``t_s`` (k,) increasing, ``xy`` (k, 2); the axis moves in straight lines between
    waypoints at the leg's constant speed, and stays at the first (last) waypoint before
    (after) the first (last) time. ``radius_mm`` the body's half width."""

    t_s: F64
    xy: F64
    radius_mm: float = 0.5 * BODY_WIDTH_MM

    def centre(self, t_s: F64) -> tuple[F64, F64]:
        """The axis position (x, y) (n,) mm at times ``t_s`` (n,) s."""
        return np.interp(t_s, self.t_s, self.xy[:, 0]), np.interp(t_s, self.t_s, self.xy[:, 1])


@dataclass(frozen=True)
class Crowd:
    """People walking through the room (see the module docstring)."""

    people: tuple[Person, ...]

    @staticmethod
    def random(
        box: tuple[float, float, float, float],
        n_people: int,
        seconds: float,
        seed: int,
        *,
        margin_mm: float = 300.0,
        speed_mm_s: tuple[float, float] = SPEED_MM_S,
        min_leg_mm: float = 1500.0,
        body_width_mm: float = BODY_WIDTH_MM,
    ) -> Crowd:
        """``n_people`` walking ``seconds`` s (and a leg beyond) through the room ``box``
        ``(x0, x1, y0, y1)`` mm: legs between uniform random points at least ``margin_mm``
        inside it and at least ``min_leg_mm`` apart, speeds uniform in ``speed_mm_s``."""
        x0, x1, y0, y1 = box
        lo_x, hi_x, lo_y, hi_y = x0 + margin_mm, x1 - margin_mm, y0 + margin_mm, y1 - margin_mm
        if not (n_people >= 0 and seconds > 0 and hi_x > lo_x and hi_y > lo_y):
            raise SceneError(
                f"crowd: need n_people >= 0, seconds > 0 and a room wider than twice the "
                f"margin, got {n_people}, {seconds}, box {box}, margin {margin_mm} mm"
            )
        if min_leg_mm >= math.hypot(hi_x - lo_x, hi_y - lo_y):
            raise SceneError(f"crowd: the room is too small for legs of {min_leg_mm:.0f} mm")
        people = []
        for p in range(n_people):
            rng = np.random.default_rng([seed, p])
            pts = [(rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y))]
            times = [0.0]
            # A head start: each person is somewhere on a leg at t = 0, not at its start.
            t = -rng.uniform(0.0, min_leg_mm / speed_mm_s[0])
            times[0] = t
            while t <= seconds:
                while True:
                    nxt = (rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y))
                    leg = math.hypot(nxt[0] - pts[-1][0], nxt[1] - pts[-1][1])
                    if leg >= min_leg_mm:
                        break
                t += leg / rng.uniform(*speed_mm_s)
                pts.append(nxt)
                times.append(t)
            people.append(Person(np.array(times), np.array(pts), 0.5 * body_width_mm))
        return Crowd(tuple(people))

    def hit_distance(self, t_s: F64, ox: F64, oy: F64, ux: F64, uy: F64) -> tuple[F64, I64]:
        """Where the beams meet a body: ``(distance, person)`` (n,), distance mm from the
        origin (inf: no body) and the person's index (-1: none), for beams from ``(ox, oy)``
        along the unit vectors ``(ux, uy)`` at times ``t_s`` (all (n,)).

        The ray ``o + s u`` meets the circle ``|x - c| = r`` at ``s = b - sqrt(b^2 - q)``
        with ``b = u . (c - o)``, ``q = |c - o|^2 - r^2``; a beam starting inside a body
        (``q < 0``) sees it at once (s = 0, as the X2 would see a person touching it)."""
        n = t_s.size
        best = np.full(n, np.inf)
        who = np.full(n, -1, np.int64)
        for p, person in enumerate(self.people):
            cx, cy = person.centre(t_s)
            dx = cx - ox
            dy = cy - oy
            b = ux * dx + uy * dy
            q = dx * dx + dy * dy - person.radius_mm**2
            disc = b * b - q
            with np.errstate(invalid="ignore"):
                s = np.where(q < 0.0, 0.0, b - np.sqrt(disc))
            hit = (disc >= 0.0) & ((q < 0.0) | (b > 0.0)) & (s < best)
            best = np.where(hit, s, best)
            who = np.where(hit, p, who)
        return best, who
