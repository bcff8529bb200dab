"""A second room of our own: a workshop bay, 8000 x 5200 mm, with three references.

Where the paper's room is long and its references sit low on three walls (A and C face each
other across it), this one is wide and shallow, with its references on three walls at
uneven heights along them: A (0, 3900) left, B (5600, 5200) top, C (2600, 0) bottom, so the
lines of sight cross the work area at other angles and a passer-by hides them in another
pattern (issue 19's second room). Plates (160 mm) face the centre of the work area, the
paper room's nominal; C is the rough target. Coordinates: room frame, mm, origin at the
bottom-left corner.

The floor marks carry the paper room's names so the same procedures run on both rooms
(the calibration's four corners N, L, G, H and its walk through them; M the centre): the
work area is the rectangle N (2500, 1500), L (5500, 1500), G (5500, 3700), H (2500, 3700).
The node ``cart-1`` has heading 90 deg and starts at M (4000, 2600).

Variants: ``nominal``, or ``pessimistic`` / ``ideal`` (the error model preset).
"""

from __future__ import annotations

from lidar_ips.core.site import CalibrationPoint, InitialPose, NodeConfig, ReferencePoint, Site
from lidar_ips.errors import SceneError
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scene import (
    DEFAULT_PLATE_THICKNESS_MM,
    Scene,
    make_scene,
    plate_facing_centre,
)

ROOM_WIDTH_MM = 8000.0
ROOM_DEPTH_MM = 5200.0
OUTLINE: tuple[tuple[float, float], ...] = (
    (0.0, 0.0),
    (ROOM_WIDTH_MM, 0.0),
    (ROOM_WIDTH_MM, ROOM_DEPTH_MM),
    (0.0, ROOM_DEPTH_MM),
)
WALL_POINTS: dict[str, tuple[float, float, tuple[float, float]]] = {
    "A": (0.0, 3900.0, (1.0, 0.0)),
    "B": (5600.0, ROOM_DEPTH_MM, (0.0, -1.0)),
    "C": (2600.0, 0.0, (0.0, 1.0)),
}
"""The references' points on their walls, with the wall's inward normal."""
MARKS: dict[str, tuple[float, float]] = {
    "N": (2500.0, 1500.0),
    "L": (5500.0, 1500.0),
    "G": (5500.0, 3700.0),
    "H": (2500.0, 3700.0),
    "M": (4000.0, 2600.0),
}
WORK_AREA_CENTRE = (4000.0, 2600.0)
PLATE_WIDTH_MM = 160.0
NODE = NodeConfig(id="cart-1", heading_deg=90.0, initial=InitialPose(4000.0, 2600.0))
ROUGH = ("C",)


def _plate(
    ref_id: str, wall: tuple[float, float, tuple[float, float]], thickness: float
) -> ReferencePoint:
    """A plate on its wall facing the work area's centre (the paper room's rule)."""
    wx, wy, normal = wall
    x, y, facing = plate_facing_centre(
        (wx, wy), normal, WORK_AREA_CENTRE, thickness, PLATE_WIDTH_MM
    )
    return ReferencePoint(
        id=ref_id,
        x=round(x, 1),
        y=round(y, 1),
        kind="plate",
        facing_deg=round(facing, 2),
        width_mm=PLATE_WIDTH_MM,
    )


def workshop_site(plate_thickness_mm: float = DEFAULT_PLATE_THICKNESS_MM) -> Site:
    """The surveyed site document of the workshop (no randomness)."""
    return Site(
        name="workshop",
        reference_points=tuple(_plate(k, w, plate_thickness_mm) for k, w in WALL_POINTS.items()),
        outline=OUTLINE,
        nodes=(NODE,),
        calibration_points=tuple(CalibrationPoint(id=k, x=x, y=y) for k, (x, y) in MARKS.items()),
    )


def workshop(
    seed: int = 0, variant: str = "nominal", error_model: ErrorModel | None = None
) -> Scene:
    """One installation (``seed``) of the workshop; see the module docstring."""
    text = variant.strip().lower() or "nominal"
    if text not in ("nominal", "pessimistic", "ideal"):
        raise SceneError(f"unknown workshop variant {variant!r}; use nominal, pessimistic or ideal")
    if error_model is None:
        error_model = {
            "pessimistic": ErrorModel.pessimistic,
            "ideal": ErrorModel.ideal,
        }.get(text, ErrorModel.nominal)()
    return make_scene(
        workshop_site(),
        seed=seed,
        error_model=error_model,
        rough_refs=ROUGH,
        name="workshop",
        variant=text,
    )
