"""A simulated installation: the surveyed site beside the truth the sensor actually sees.

A :class:`Scene` holds

* ``site``: a :class:`lidar_ips.core.site.Site` with the *surveyed* values, exactly what
  an operator would type into the site document and what the positioning pipeline gets;
* the **truth**: where the reference targets really are (``truth = survey + error``, drawn
  per installation from the :class:`~lidar_ips.sim.error_model.ErrorModel`), where the
  floor marks really are, the real walls, each surface's constant range bias and
  roughness, and each node's range scale error;
* ``geometry``: the truth compiled into segments and circles for ray casting
  (:func:`lidar_ips.core.geometry.cast_rays`).

Target geometry (room frame, mm):

* **Plate**: a flat front face of ``width_mm`` centred on the reference's ``(x, y)``,
  normal ``facing_deg`` (the direction the face looks). When a wall runs within
  ``MOUNT_TOLERANCE_MM`` of the face centre and the face looks away from it, the plate is
  *mounted* on that wall: two side edges join the face's ends to their feet on the wall line
  and the wall is cut between the feet (the plate body fills the space between face and
  wall, so the geometry stays consistent whether the drawn survey error moved the face out
  of or into the wall). Otherwise the plate is free-standing with a body ``thickness_mm``
  deep behind the face (sides and a back face).
* **Pole**: a circle of ``radius_mm`` around the axis ``(x, y)``.
* **Walls**: segments, by default the site outline (closed polygon).

Randomness: one seed is one installation. Each quantity is drawn from its own child stream
``np.random.default_rng([seed, STREAM])`` so changing one draw does not shift the others.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Final

import numpy as np
import numpy.typing as npt

from lidar_ips.core.geometry import (
    as_segments,
    plate_segment,
    polygon_segments,
)
from lidar_ips.core.site import (
    CalibrationPoint,
    NodeConfig,
    ReferenceKind,
    ReferencePoint,
    Site,
)
from lidar_ips.errors import SceneError
from lidar_ips.sim.error_model import ErrorModel

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
I8 = npt.NDArray[np.int8]
BOOL = npt.NDArray[np.bool_]

ROLE_WALL: Final = 0
ROLE_FACE: Final = 1
ROLE_EDGE: Final = 2
ROLE_BACK: Final = 3

DEFAULT_PLATE_THICKNESS_MM = 20.0
"""How far a plate stands proud of its wall (issue: "e.g. 20 mm")."""
MOUNT_TOLERANCE_MM = 250.0
"""A plate whose face centre is this close to a wall is mounted on it."""

# Child random streams of an installation seed.
_STREAM_SURVEY: Final = 1
_STREAM_BIAS: Final = 2
_STREAM_FLOOR: Final = 3
_STREAM_WALL: Final = 4
_STREAM_SCALE: Final = 5


@dataclass(frozen=True)
class TrueReference:
    """Where a reference target really is and how its surface ranges.

    ``x, y``: true front-face centre (plate) or axis (pole), room frame, mm.
    ``bias_mm``: constant range bias of this surface; ``rough``: the incidence bias of
    the error model applies. ``thickness_mm``: body depth of a free-standing plate.
    """

    id: str
    x: float
    y: float
    kind: ReferenceKind
    facing_deg: float | None
    width_mm: float | None
    radius_mm: float | None
    bias_mm: float
    rough: bool
    thickness_mm: float = DEFAULT_PLATE_THICKNESS_MM

    @property
    def xy(self) -> F64:
        return np.array([self.x, self.y], dtype=np.float64)


@dataclass(frozen=True, eq=False)
class SceneGeometry:
    """The truth as ray-casting input.

    Segments (m, 2, 2) with per segment ``segment_surface`` (index into the surfaces) and
    ``segment_role`` (``ROLE_WALL`` / ``ROLE_FACE`` / ``ROLE_EDGE`` / ``ROLE_BACK``);
    circles (k, 3) with ``circle_surface``. Surfaces (s,): the ``n_references`` references
    first (in site order), then one per wall (``wall0``, ``wall1``, ...);
    ``surface_bias_mm`` and ``surface_rough`` per surface.
    """

    segments: F64
    segment_surface: I64
    segment_role: I8
    circles: F64
    circle_surface: I64
    surface_ids: tuple[str, ...]
    surface_bias_mm: F64
    surface_rough: BOOL
    n_references: int

    def surface_index(self, surface_id: str) -> int:
        try:
            return self.surface_ids.index(surface_id)
        except ValueError:
            raise SceneError(f"no surface {surface_id!r}") from None

    def reference_segments(self, ref_index: int) -> F64:
        """(j, 2, 2) segments of reference ``ref_index`` (face, edges, back)."""
        return np.asarray(self.segments[self.segment_surface == ref_index], dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Scene:
    """A site (survey) plus its truth; see the module docstring."""

    name: str
    variant: str
    seed: int
    site: Site
    references: tuple[TrueReference, ...]
    calibration_points: tuple[CalibrationPoint, ...]
    walls: F64
    wall_bias_mm: F64
    range_scale: Mapping[str, float]
    error_model: ErrorModel
    geometry: SceneGeometry = field(repr=False)

    def node(self, node_id: str) -> NodeConfig:
        """The site's node config; ``SceneError`` naming the known ids when absent."""
        for n in self.site.nodes:
            if n.id == node_id:
                return n
        known = ", ".join(n.id for n in self.site.nodes) or "none"
        raise SceneError(f"scene {self.name!r} has no node {node_id!r} (nodes: {known})")

    def reference(self, ref_id: str) -> TrueReference:
        for r in self.references:
            if r.id == ref_id:
                return r
        raise SceneError(f"scene {self.name!r} has no reference {ref_id!r}")

    def true_site(self) -> Site:
        """The site with true reference positions and true floor marks (for truth work)."""
        refs = tuple(
            ReferencePoint(
                id=r.id,
                x=r.x,
                y=r.y,
                kind=r.kind,
                facing_deg=r.facing_deg,
                width_mm=r.width_mm,
                radius_mm=r.radius_mm,
            )
            for r in self.references
        )
        return Site(
            name=self.site.name,
            reference_points=refs,
            outline=self.site.outline,
            nodes=self.site.nodes,
            calibration_points=self.calibration_points,
        )

    def survey_error_mm(self) -> F64:
        """(n_refs, 2) truth minus survey of the reference coordinates, mm."""
        truth = np.array([[r.x, r.y] for r in self.references], dtype=np.float64)
        return truth - self.site.ref_xy()


# --------------------------------------------------------------------------- building


def plate_facing_centre(
    wall_xy: tuple[float, float],
    normal: tuple[float, float],
    centre: tuple[float, float],
    thickness_mm: float,
    width_mm: float,
) -> tuple[float, float, float]:
    """A plate on a wall at ``wall_xy`` (inward unit ``normal``) facing ``centre``: its face
    centre ``(x, y)`` and facing (deg, CCW from +x, in [0, 360)), unrounded. The face centre
    stands off the wall point along the normal by ``thickness + (width / 2) |sin tilt|``
    (``tilt`` the facing's angle from the normal), so the tilted plate's rear corner clears the
    wall by the thickness; the facing depends on the centre, which depends on the facing, so a
    few fixed-point steps settle both far below the 0.01 deg they are written with."""
    wx, wy = wall_xy
    nx, ny = normal
    normal_deg = math.degrees(math.atan2(ny, nx))
    cx, cy = centre
    off, facing = thickness_mm, normal_deg
    for _ in range(5):
        facing = math.degrees(math.atan2(cy - (wy + off * ny), cx - (wx + off * nx)))
        tilt = math.radians(facing - normal_deg)
        off = thickness_mm + 0.5 * width_mm * abs(math.sin(tilt))
    return wx + off * nx, wy + off * ny, facing % 360.0


def _uniform(rng: np.random.Generator, bounds: tuple[float, float], n: int) -> F64:
    lo, hi = bounds
    if hi < lo:
        raise SceneError(f"bad bounds {bounds}: high < low")
    return rng.uniform(lo, hi, n) if hi > lo else np.full(n, lo, np.float64)


def make_scene(
    site: Site,
    *,
    seed: int = 0,
    error_model: ErrorModel | None = None,
    rough_refs: Sequence[str] = (),
    walls: npt.ArrayLike | None = None,
    plate_thickness_mm: float = DEFAULT_PLATE_THICKNESS_MM,
    name: str | None = None,
    variant: str = "custom",
) -> Scene:
    """Draw one installation of ``site``: the truth behind its surveyed values.

    ``walls``: (w, 2, 2) true wall segments (default: the closed site outline, or none).
    ``rough_refs``: reference ids with a rough surface (rough bias range and incidence
    bias). Per installation (``seed``): reference truth = survey + N(0, survey_sigma) per
    coordinate; floor-mark truth = survey + N(0, floor_mark_sigma); a constant range bias
    per reference (``rough_bias_mm`` or ``reference_bias_mm``) and per wall
    (``wall_bias_mm``); a range scale factor N(0, range_scale_sigma) per node.
    """
    em = error_model if error_model is not None else ErrorModel.nominal()
    if plate_thickness_mm < 0:
        raise SceneError(f"plate thickness must be >= 0, got {plate_thickness_mm}")
    ids = [r.id for r in site.reference_points]
    if len(set(ids)) != len(ids):
        raise SceneError(f"duplicate reference ids in site {site.name!r}: {ids}")
    unknown = sorted(set(rough_refs) - set(ids))
    if unknown:
        raise SceneError(f"rough references {unknown} are not in the site (have {ids})")
    for r in site.reference_points:
        if r.kind == "plate" and r.facing_deg is None:
            raise SceneError(f"plate {r.id!r} needs facing_deg to be simulated")
        if r.kind == "pole" and (r.radius_mm is None or r.radius_mm <= 0):
            raise SceneError(f"pole {r.id!r} needs a positive radius_mm")

    if walls is None:
        outline = site.outline_array()
        wall_arr = polygon_segments(outline) if outline is not None else np.zeros((0, 2, 2))
    else:
        wall_arr = as_segments(walls)

    n_ref = len(site.reference_points)
    survey_err = np.random.default_rng([seed, _STREAM_SURVEY]).normal(
        0.0, em.survey_sigma_mm, (n_ref, 2)
    )
    bias_rng = np.random.default_rng([seed, _STREAM_BIAS])
    rough_set = set(rough_refs)
    refs: list[TrueReference] = []
    for i, r in enumerate(site.reference_points):
        rough = r.id in rough_set
        # Draw both so the stream position does not depend on which refs are rough.
        b_smooth = float(_uniform(bias_rng, em.reference_bias_mm, 1)[0])
        b_rough = float(_uniform(bias_rng, em.rough_bias_mm, 1)[0])
        refs.append(
            TrueReference(
                id=r.id,
                x=r.x + float(survey_err[i, 0]),
                y=r.y + float(survey_err[i, 1]),
                kind=r.kind,
                facing_deg=r.facing_deg,
                width_mm=r.plate_width_mm if r.kind == "plate" else None,
                radius_mm=r.radius_mm,
                bias_mm=b_rough if rough else b_smooth,
                rough=rough,
                thickness_mm=plate_thickness_mm,
            )
        )

    n_cal = len(site.calibration_points)
    floor_err = np.random.default_rng([seed, _STREAM_FLOOR]).normal(
        0.0, em.floor_mark_sigma_mm, (n_cal, 2)
    )
    cal = tuple(
        CalibrationPoint(id=p.id, x=p.x + float(floor_err[i, 0]), y=p.y + float(floor_err[i, 1]))
        for i, p in enumerate(site.calibration_points)
    )
    wall_bias = _uniform(
        np.random.default_rng([seed, _STREAM_WALL]), em.wall_bias_mm, wall_arr.shape[0]
    )
    scale_draw = np.random.default_rng([seed, _STREAM_SCALE]).normal(
        0.0, em.range_scale_sigma, max(1, len(site.nodes))
    )
    scales = {n.id: float(scale_draw[i]) for i, n in enumerate(site.nodes)}

    geometry = build_geometry(refs, wall_arr, wall_bias)
    return Scene(
        name=name if name is not None else site.name,
        variant=variant,
        seed=seed,
        site=site,
        references=tuple(refs),
        calibration_points=cal,
        walls=wall_arr,
        wall_bias_mm=wall_bias,
        range_scale=MappingProxyType(scales),
        error_model=em,
        geometry=geometry,
    )


def _subtract_intervals(gaps: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Pieces of [0, 1] left after removing the union of ``gaps``."""
    pieces: list[tuple[float, float]] = []
    pos = 0.0
    for lo, hi in sorted((max(0.0, a), min(1.0, b)) for a, b in gaps):
        if hi <= lo:
            continue
        if lo > pos:
            pieces.append((pos, lo))
        pos = max(pos, hi)
    if pos < 1.0:
        pieces.append((pos, 1.0))
    return pieces


def build_geometry(
    references: Sequence[TrueReference], walls: npt.ArrayLike, wall_bias_mm: npt.ArrayLike
) -> SceneGeometry:
    """Compile true references and walls into ray-casting segments and circles.

    See the module docstring for the plate body model (mounted or free-standing).
    """
    wall_arr = as_segments(walls)
    n_ref = len(references)
    segs: list[F64] = []
    seg_surface: list[int] = []
    seg_role: list[int] = []
    circles: list[tuple[float, float, float]] = []
    circle_surface: list[int] = []
    gaps: list[list[tuple[float, float]]] = [[] for _ in range(wall_arr.shape[0])]

    def add(seg: F64, surface: int, role: int) -> None:
        if float(np.hypot(*(seg[1] - seg[0]))) > 1e-6:
            segs.append(seg)
            seg_surface.append(surface)
            seg_role.append(role)

    for i, r in enumerate(references):
        if r.kind == "pole":
            assert r.radius_mm is not None
            circles.append((r.x, r.y, r.radius_mm))
            circle_surface.append(i)
            continue
        assert r.facing_deg is not None
        width = r.width_mm if r.width_mm is not None else 160.0
        face = plate_segment(r.x, r.y, r.facing_deg, width)
        add(face, i, ROLE_FACE)
        f = np.array([np.cos(np.radians(r.facing_deg)), np.sin(np.radians(r.facing_deg))])
        mount = _mount_wall(r.xy, f, wall_arr)
        if mount is None:
            back = face - r.thickness_mm * f[None, :]
            add(np.stack([face[0], back[0]]), i, ROLE_EDGE)
            add(np.stack([face[1], back[1]]), i, ROLE_EDGE)
            add(back, i, ROLE_BACK)
            continue
        p, q = wall_arr[mount]
        e = q - p
        ee = float(e @ e)
        s_ends = [(float((end - p) @ e) / ee) for end in face]
        for end, s in zip(face, s_ends, strict=True):
            add(np.stack([end, p + s * e]), i, ROLE_EDGE)
        gaps[mount].append((min(s_ends), max(s_ends)))

    wall_bias = np.asarray(wall_bias_mm, dtype=np.float64).reshape(-1)
    for j in range(wall_arr.shape[0]):
        p, q = wall_arr[j]
        for lo, hi in _subtract_intervals(gaps[j]):
            add(np.stack([p + lo * (q - p), p + hi * (q - p)]), n_ref + j, ROLE_WALL)

    surface_ids = tuple(r.id for r in references) + tuple(
        f"wall{j}" for j in range(wall_arr.shape[0])
    )
    bias = np.concatenate([np.array([r.bias_mm for r in references], np.float64), wall_bias])
    rough = np.concatenate(
        [np.array([r.rough for r in references], bool), np.zeros(wall_arr.shape[0], bool)]
    )
    return SceneGeometry(
        segments=np.array(segs, np.float64).reshape(-1, 2, 2),
        segment_surface=np.array(seg_surface, np.int64),
        segment_role=np.array(seg_role, np.int8),
        circles=np.array(circles, np.float64).reshape(-1, 3),
        circle_surface=np.array(circle_surface, np.int64),
        surface_ids=surface_ids,
        surface_bias_mm=bias,
        surface_rough=rough,
        n_references=n_ref,
    )


def _mount_wall(centre: F64, facing: F64, walls: F64) -> int | None:
    """Index of the wall a plate at ``centre`` facing ``facing`` is mounted on, or None.

    The nearest wall within ``MOUNT_TOLERANCE_MM`` whose line the face looks away from
    (|facing . wall normal| > cos 80 deg, so a plate square to a wall is not mounted on it).
    """
    if walls.shape[0] == 0:
        return None
    p = walls[:, 0]
    e = walls[:, 1] - p
    ee = np.sum(e * e, axis=1)
    s = np.clip(np.sum((centre[None, :] - p) * e, axis=1) / np.where(ee > 0, ee, 1.0), 0, 1)
    dist = np.hypot(*(p + s[:, None] * e - centre[None, :]).T)
    normal = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.sqrt(np.where(ee > 0, ee, 1.0))[:, None]
    square = np.abs(normal @ facing) > np.cos(np.radians(80.0))
    ok = (dist <= MOUNT_TOLERANCE_MM) & square
    if not np.any(ok):
        return None
    return int(np.flatnonzero(ok)[np.argmin(dist[ok])])
