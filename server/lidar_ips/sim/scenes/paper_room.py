"""The paper's room as a scene: 5970 x 7647 mm, references A, B, C, test points D ... N.

Coordinates are the paper's (seed paper, its room figure and Table 2; restated in
``docs/research/accuracy.md``): room frame, mm, origin at the bottom-left corner, x across
(0 .. 5970), y along (0 .. 7647). The paper gives each reference as a point *on its wall*:
A (0, 1406) left, B (2536, 7647) top, C (5970, 1406) right. Our targets have a body, so the
surveyed reference coordinate (the centre of a plate's front face, a pole's axis) stands
off that wall point along the wall's inward normal:

* plate: ``plate_thickness_mm + (width / 2) |sin tilt|``, where ``tilt`` is the angle
  between the facing and the wall normal, so the rear corner of a tilted plate clears the
  wall by the thickness (A nominal: 20 + 80 sin 42 deg = 73.5 mm);
* pole: ``radius + plate_thickness_mm`` (a tube on a bracket, 20 mm off the wall).

Variants (``variant``: modifiers joined by ``+``; ``nominal`` is none of them):

* ``nominal``: plates facing the centre of the test area (accuracy.md section 1: "plates
  facing the room centre (nominal)"; incidence <= 21 deg from the test points);
* ``flush``: plates facing square out of their wall (accuracy.md's flush row, 21-60 deg);
* ``poles``: matte cylinders of radius 60 mm (120 mm diameter, accuracy.md section 6 item 3);
* ``e-left`` (alias ``fourth``): a 4th reference E at (0, 4300) on the left wall, the best
  4th spot by CRLB (accuracy.md section 2); ``e-bottom``: E at (2985, 0) instead;
* ``pessimistic`` / ``ideal``: the error model preset (unless ``error_model`` is given).

C is the rough target in every variant (accuracy.md section 1: "C's uneven surface").
The node ``cart-1`` has heading 90 deg (its X2 0 deg mark looks along +y) and starts at
(2600, 3000).
"""

from __future__ import annotations

import math

from lidar_ips.core.site import CalibrationPoint, InitialPose, NodeConfig, ReferencePoint, Site
from lidar_ips.errors import SceneError
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scene import (
    DEFAULT_PLATE_THICKNESS_MM,
    Scene,
    make_scene,
    plate_facing_centre,
)

ROOM_WIDTH_MM = 5970.0
ROOM_LENGTH_MM = 7647.0
OUTLINE: tuple[tuple[float, float], ...] = (
    (0.0, 0.0),
    (ROOM_WIDTH_MM, 0.0),
    (ROOM_WIDTH_MM, ROOM_LENGTH_MM),
    (0.0, ROOM_LENGTH_MM),
)

# Inward unit normals of the four walls.
_LEFT = (1.0, 0.0)
_RIGHT = (-1.0, 0.0)
_TOP = (0.0, -1.0)
_BOTTOM = (0.0, 1.0)

WALL_POINTS: dict[str, tuple[float, float, tuple[float, float]]] = {
    "A": (0.0, 1406.0, _LEFT),
    "B": (2536.0, 7647.0, _TOP),
    "C": (5970.0, 1406.0, _RIGHT),
}
"""The paper's reference points on their walls, with the wall's inward normal."""
E_LEFT = (0.0, 4300.0, _LEFT)
E_BOTTOM = (2985.0, 0.0, _BOTTOM)

TEST_POINTS: dict[str, tuple[float, float]] = {
    "D": (2523.0, 4419.0),
    "G": (3352.0, 4433.0),
    "H": (1748.0, 4411.0),
    "I": (3386.0, 3733.0),
    "J": (2587.0, 3720.0),
    "K": (1751.0, 3703.0),
    "L": (3394.0, 3092.0),
    "M": (2603.0, 3058.0),
    "N": (1764.0, 3035.0),
}
"""Measurement / calibration points of the paper's Table 2."""

TEST_AREA_CENTRE: tuple[float, float] = (
    sum(p[0] for p in TEST_POINTS.values()) / len(TEST_POINTS),
    sum(p[1] for p in TEST_POINTS.values()) / len(TEST_POINTS),
)
"""Mean of the nine test points, (2567.6, 3733.8): where nominal plates look."""

PLATE_WIDTH_MM = 160.0
POLE_RADIUS_MM = 60.0
NODE = NodeConfig(id="cart-1", heading_deg=90.0, initial=InitialPose(2600.0, 3000.0))
ROUGH = ("C",)

_MODIFIERS = ("flush", "poles", "e-left", "fourth", "e-bottom", "pessimistic", "ideal")


def parse_variant(variant: str) -> frozenset[str]:
    """The modifiers of a variant string (``nominal`` = none); ``SceneError`` if unknown."""
    text = variant.strip().lower()
    if text in ("", "nominal"):
        return frozenset()
    mods = {m.strip() for m in text.split("+") if m.strip()}
    mods.discard("nominal")
    bad = sorted(mods - set(_MODIFIERS))
    if bad:
        raise SceneError(
            f"unknown paper-room variant {', '.join(bad)}; use 'nominal' or modifiers "
            f"joined by '+' from {', '.join(_MODIFIERS)}"
        )
    if "fourth" in mods:
        mods = (mods - {"fourth"}) | {"e-left"}
    if {"e-left", "e-bottom"} <= mods:
        raise SceneError("choose one of e-left and e-bottom for the 4th reference")
    if {"pessimistic", "ideal"} <= mods:
        raise SceneError("choose one of pessimistic and ideal")
    return frozenset(mods)


def _reference(
    ref_id: str,
    wall: tuple[float, float, tuple[float, float]],
    mods: frozenset[str],
    plate_thickness_mm: float,
) -> ReferencePoint:
    wx, wy, (nx, ny) = wall
    normal_deg = math.degrees(math.atan2(ny, nx))
    if "poles" in mods:
        off = POLE_RADIUS_MM + plate_thickness_mm
        return ReferencePoint(
            id=ref_id, x=wx + off * nx, y=wy + off * ny, kind="pole", radius_mm=POLE_RADIUS_MM
        )
    if "flush" in mods:
        x, y, facing = wx + plate_thickness_mm * nx, wy + plate_thickness_mm * ny, normal_deg
    else:
        x, y, facing = plate_facing_centre(
            (wx, wy), (nx, ny), TEST_AREA_CENTRE, plate_thickness_mm, PLATE_WIDTH_MM
        )
    return ReferencePoint(
        id=ref_id,
        x=round(x, 1),
        y=round(y, 1),
        kind="plate",
        facing_deg=round(facing % 360.0, 2),
        width_mm=PLATE_WIDTH_MM,
    )


def paper_room_site(
    variant: str = "nominal", plate_thickness_mm: float = DEFAULT_PLATE_THICKNESS_MM
) -> Site:
    """The surveyed site document of a paper-room variant (no randomness)."""
    mods = parse_variant(variant)
    walls = dict(WALL_POINTS)
    if "e-left" in mods:
        walls["E"] = E_LEFT
    elif "e-bottom" in mods:
        walls["E"] = E_BOTTOM
    refs = tuple(_reference(k, w, mods, plate_thickness_mm) for k, w in walls.items())
    cal = tuple(CalibrationPoint(id=k, x=x, y=y) for k, (x, y) in TEST_POINTS.items())
    return Site(
        name="paper-room",
        reference_points=refs,
        outline=OUTLINE,
        nodes=(NODE,),
        calibration_points=cal,
    )


def paper_room(
    seed: int = 0,
    variant: str = "nominal",
    error_model: ErrorModel | None = None,
    plate_thickness_mm: float = DEFAULT_PLATE_THICKNESS_MM,
) -> Scene:
    """One installation (``seed``) of the paper's room; see the module docstring."""
    mods = parse_variant(variant)
    if error_model is None:
        if "pessimistic" in mods:
            error_model = ErrorModel.pessimistic()
        elif "ideal" in mods:
            error_model = ErrorModel.ideal()
        else:
            error_model = ErrorModel.nominal()
    site = paper_room_site(variant, plate_thickness_mm)
    canonical = "+".join(m for m in _MODIFIERS if m in mods) or "nominal"
    return make_scene(
        site,
        seed=seed,
        error_model=error_model,
        rough_refs=ROUGH,
        plate_thickness_mm=plate_thickness_mm,
        name="paper-room",
        variant=canonical,
    )
