"""The site document: JSON or YAML text <-> :class:`lidar_ips.core.site.Site`.

The format is described in ``docs/site-document.md`` and published as a JSON Schema in
``docs/site.schema.json``, generated from the pydantic models below by
``python -m lidar_ips.site_document --schema > docs/site.schema.json`` (a test fails when
the file drifts from :func:`site_json_schema`).

Frames and units: room frame, millimetres, x to the right, y up; bearings (``facing_deg``,
``heading_deg``) in degrees counter-clockwise from +x, kept as given (not normalised).
A node's ``heading_deg`` is the room bearing of its X2's 0-degree mark; X2 angles grow
clockwise, so a return at X2 angle ``a`` lies at room bearing ``heading_deg - a``
(:func:`lidar_ips.core.x2.x2_to_room_bearing_deg`).

Validation runs in two passes and reports every problem it finds, one per line, each as
``field.path: message`` (``reference_points[1].id: duplicate id 'A' ...``):

1. structure, by the pydantic models (strict types: no bool or string where a number is
   expected, finite numbers, no unknown fields, no null, positive sizes, kind-specific
   fields);
2. cross-field rules, on whatever parts of the raw document are well-formed enough to
   check: duplicate ids within each list, a simple outline (no zero-length edges, no
   crossing edges), and every point within :data:`OUTLINE_TOLERANCE_MM` of the outline.

Only a document that passes both becomes a :class:`Site`. The published JSON Schema
expresses pass 1 (except finiteness, which JSON text cannot violate); pass 2 is beyond
JSON Schema.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Mapping, Sequence, Sized
from pathlib import Path
from typing import Annotated, Any, Final, Literal, NamedTuple, NoReturn

import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
)
from pydantic.json_schema import GenerateJsonSchema, JsonSchemaValue
from pydantic_core import ErrorDetails as _ErrorDetails
from pydantic_core import PydanticCustomError, core_schema

from lidar_ips.core import limits
from lidar_ips.core.site import (
    CalibrationPoint,
    InitialPose,
    NodeConfig,
    ReferencePoint,
    Site,
    distance_outside_polygon,
    point_set_width,
    polygon_defects,
)
from lidar_ips.errors import SiteError

SCHEMA_ID: Final = "urn:lidar-ips:site-document:v1"
SCHEMA_DIALECT: Final = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_COMMAND: Final = "python -m lidar_ips.site_document --schema > docs/site.schema.json"
OUTLINE_TOLERANCE_MM: Final = 1.0
"""How far (mm) a point may lie outside the outline: plates sit on the wall line itself, so
survey rounding puts some a hair outside; anything further is a typo or a wrong frame."""

DocumentFormat = Literal["json", "yaml"]
ROOT: Final = "document"
"""The path named in problems about the document as a whole."""


class SiteProblem(NamedTuple):
    """One problem in a site document: where (``reference_points[1].id``) and what."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


# --------------------------------------------------------------------------- models


def _not_null(value: object) -> object:
    # Optional fields are omitted, never null: a YAML key left without a value (a forgotten
    # heading) would otherwise pass silently as "not given".
    if value is None:
        raise PydanticCustomError("null_not_allowed", "must not be null (omit the field instead)")
    return value


_ID_PATTERN = r"^\S(.*\S)?$"

Id = Annotated[
    str,
    Field(
        min_length=1,
        max_length=limits.MAX_ID_LENGTH,
        pattern=_ID_PATTERN,
        description=(
            f"Non-empty, one line, no leading or trailing whitespace, at most "
            f"{limits.MAX_ID_LENGTH} characters."
        ),
    ),
]
Name = Annotated[
    str,
    Field(
        min_length=1,
        max_length=limits.MAX_NAME_LENGTH,
        pattern=_ID_PATTERN,
        description=(
            f"Non-empty, one line, no leading or trailing whitespace, at most "
            f"{limits.MAX_NAME_LENGTH} characters."
        ),
    ),
]
Coordinate = Annotated[float, Field(ge=-limits.MAX_COORDINATE_MM, le=limits.MAX_COORDINATE_MM)]
"""A room-frame coordinate, mm, within the documented range."""
Angle = Annotated[float, Field(ge=-limits.MAX_ANGLE_DEG, le=limits.MAX_ANGLE_DEG)]
PlateWidth = Annotated[float, Field(ge=limits.MIN_PLATE_WIDTH_MM, le=limits.MAX_PLATE_WIDTH_MM)]
PoleRadius = Annotated[float, Field(ge=limits.MIN_POLE_RADIUS_MM, le=limits.MAX_POLE_RADIUS_MM)]
Vertex = Annotated[
    list[Coordinate],
    Field(min_length=2, max_length=2, description="[x, y] in mm, room frame."),
]

Outline = Annotated[list[Vertex], Field(min_length=3, max_length=limits.MAX_OUTLINE_VERTICES)]


class _Doc(BaseModel):
    # strict: no bool/str coercion to numbers (strict float still takes JSON integers);
    # allow_inf_nan=False: NaN and +-inf (which json.loads accepts) are rejected.
    # python-re: the id pattern then means what it means to Python's jsonschema validator
    # (Rust's \S and Python's \S disagree on a few control characters).
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        allow_inf_nan=False,
        frozen=True,
        regex_engine="python-re",
    )


class PlateDoc(_Doc):
    """A flat reference target; (x, y) is the centre of its front face."""

    id: Id
    kind: Literal["plate"] = Field(description="A flat target on a wall or stand.")
    x: Coordinate = Field(description="Centre of the front face, mm, room frame.")
    y: Coordinate = Field(description="Centre of the front face, mm, room frame.")
    facing_deg: Angle = Field(
        description="Room bearing the face looks towards, degrees CCW from +x (kept as given)."
    )
    width_mm: Annotated[PlateWidth | None, BeforeValidator(_not_null)] = Field(
        default=None, description="Face width in mm (default 160, the paper's plates)."
    )


class PoleDoc(_Doc):
    """A cylindrical reference target; (x, y) is its axis."""

    id: Id
    kind: Literal["pole"] = Field(description="A vertical cylinder.")
    x: Coordinate = Field(description="Axis position, mm, room frame.")
    y: Coordinate = Field(description="Axis position, mm, room frame.")
    radius_mm: PoleRadius = Field(description="Cylinder radius in mm.")


ReferencePointDoc = Annotated[PlateDoc | PoleDoc, Field(discriminator="kind")]
"""A reference point: a :class:`PlateDoc` or a :class:`PoleDoc`, chosen by ``kind``."""

_KIND_FIELDS: Final[dict[str, frozenset[str]]] = {
    "plate": frozenset(PlateDoc.model_fields),
    "pole": frozenset(PoleDoc.model_fields),
}


class InitialPoseDoc(_Doc):
    """Where a node starts, to seed tracking before its first fix."""

    x: Coordinate = Field(description="mm, room frame.")
    y: Coordinate = Field(description="mm, room frame.")


class NodeDoc(_Doc):
    """A moving node (one X2)."""

    id: Id
    heading_deg: Annotated[Angle | None, BeforeValidator(_not_null)] = Field(
        default=None,
        description=(
            "Room bearing of the X2's 0-degree mark, degrees CCW from +x (kept as given). "
            "X2 angles grow clockwise: a return at X2 angle a lies at room bearing "
            "heading_deg - a."
        ),
    )
    initial: Annotated[InitialPoseDoc | None, BeforeValidator(_not_null)] = Field(
        default=None, description="Starting position, mm, room frame."
    )


class CalibrationPointDoc(_Doc):
    """A surveyed spot where a node is placed to calibrate range corrections."""

    id: Id
    x: Coordinate = Field(description="mm, room frame.")
    y: Coordinate = Field(description="mm, room frame.")


class SiteDocument(_Doc):
    """A surveyed room: reference targets, outline, nodes and calibration points."""

    schema_uri: Annotated[
        Annotated[str, Field(max_length=limits.MAX_SCHEMA_URI_LENGTH)] | None,
        BeforeValidator(_not_null),
    ] = Field(
        default=None,
        alias="$schema",
        description="Optional, ignored: lets editors find this schema.",
    )
    name: Name = Field(description="Site name.")
    outline: Annotated[Outline | None, BeforeValidator(_not_null)] = Field(
        default=None,
        description=(
            "Room polygon, mm, room frame, >= 3 vertices, first not repeated, either "
            "orientation; must be simple. When given, every point lies inside it or within "
            f"{OUTLINE_TOLERANCE_MM:g} mm of it."
        ),
    )
    reference_points: list[ReferencePointDoc] = Field(
        min_length=limits.MIN_REFERENCE_POINTS,
        max_length=limits.MAX_REFERENCE_POINTS,
        description=(
            f"Fixed targets the nodes range to; ids unique; at least "
            f"{limits.MIN_REFERENCE_POINTS} (to position and to calibrate), no two within "
            f"{limits.MIN_REFERENCE_SEPARATION_MM:g} mm, not all within "
            f"{limits.MIN_REFERENCE_SPREAD_MM:g} mm of one line."
        ),
    )
    nodes: list[NodeDoc] = Field(
        default_factory=list, max_length=limits.MAX_NODES, description="Moving nodes; ids unique."
    )
    calibration_points: list[CalibrationPointDoc] = Field(
        default_factory=list,
        max_length=limits.MAX_CALIBRATION_POINTS,
        description="Surveyed calibration spots; ids unique.",
    )


# --------------------------------------------------------------------------- JSON Schema


class _SchemaGenerator(GenerateJsonSchema):
    """Pydantic's generator, adjusted to what the parser accepts and to read cleanly."""

    def nullable_schema(self, schema: core_schema.NullableSchema) -> JsonSchemaValue:
        # Every nullable here is "optional, never null" (see _not_null): publish the inner type.
        return self.generate_inner(schema["schema"])

    def default_schema(self, schema: core_schema.WithDefaultSchema) -> JsonSchemaValue:
        json_schema = super().default_schema(schema)
        if json_schema.get("default", 0) is None:
            del json_schema["default"]
        return json_schema

    def field_title_should_be_set(self, schema: Any) -> bool:
        return False


def site_json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of the site document, as published in docs/."""
    body = SiteDocument.model_json_schema(
        by_alias=True, mode="validation", schema_generator=_SchemaGenerator
    )
    body.pop("title", None)
    body.pop("description", None)
    return {
        "$comment": f"Generated by `{SCHEMA_COMMAND}`; do not edit by hand.",
        "$schema": SCHEMA_DIALECT,
        "$id": SCHEMA_ID,
        "title": "lidar-ips site document",
        "description": (
            "A surveyed room for lidar-ips: reference targets (plates, poles), optional "
            "outline, nodes and calibration points. Room frame: mm, x right, y up, bearings "
            "in degrees CCW from +x. Not expressible here and checked by the parser only: "
            "finite numbers, ids unique within each list, a simple outline, points inside "
            f"the outline (tolerance {OUTLINE_TOLERANCE_MM:g} mm). See docs/site-document.md."
        ),
        **body,
    }


def site_json_schema_text() -> str:
    """:func:`site_json_schema` as the exact text of docs/site.schema.json."""
    return json.dumps(site_json_schema(), indent=2, ensure_ascii=False) + "\n"


# --------------------------------------------------------------------------- validation


_PLAIN_KEY = re.compile(r"[A-Za-z_$][A-Za-z0-9_$]*")


def _path(loc: Sequence[int | str]) -> str:
    """``('reference_points', 1, 'id')`` -> ``reference_points[1].id``.

    Keys that are not plain names are quoted as JSON strings (``nodes[0]["a b"]``), so a
    stray key with a line break cannot split a problem over two lines.
    """
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif _PLAIN_KEY.fullmatch(part):
            out += f".{part}" if out else part
        else:
            out += f"[{json.dumps(part)}]"
    return out or ROOT


def _json_type(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, Mapping):
        return "object"
    if isinstance(value, list):
        return "array"
    return type(value).__name__


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _problem_from_error(error: _ErrorDetails) -> SiteProblem:
    loc = list(error["loc"])
    # A discriminated union puts the tag in the location (reference_points, 0, 'plate', 'x');
    # the tag is the value of `kind`, not a field, so drop it.
    kind_of: str | None = None
    if (
        len(loc) >= 3
        and loc[0] == "reference_points"
        and isinstance(loc[1], int)
        and loc[2] in _KIND_FIELDS
    ):
        kind_of = str(loc.pop(2))
    etype = error["type"]
    value = error.get("input")
    ctx = error.get("ctx") or {}
    if etype == "union_tag_not_found":
        return SiteProblem(_path([*loc, "kind"]), "required: 'plate' or 'pole'")
    if etype == "union_tag_invalid":
        tag = value.get("kind") if isinstance(value, Mapping) else None
        return SiteProblem(_path([*loc, "kind"]), f"must be 'plate' or 'pole', got {_short(tag)}")
    if etype == "invalid_key":
        return SiteProblem(
            _path(loc[:-1]), f"keys must be strings, got {_json_type(value)} {_short(value)}"
        )
    path = _path(loc)
    if etype == "extra_forbidden":
        name = str(loc[-1]) if loc else ""
        if kind_of is not None and len(loc) == 3:
            other = "pole" if kind_of == "plate" else "plate"
            if name in _KIND_FIELDS[other]:
                return SiteProblem(path, f"not allowed for kind '{kind_of}' (only for {other}s)")
        return SiteProblem(path, "unknown field")
    if etype == "missing":
        return SiteProblem(path, "required field missing")
    if etype in ("float_type", "string_type", "list_type", "model_type", "dict_type") or (
        etype == "model_attributes_type"
    ):
        expected = {
            "float_type": "a number",
            "string_type": "a string",
            "list_type": "an array",
        }.get(etype, "an object")
        if etype == "float_type" and isinstance(value, int) and not isinstance(value, bool):
            return SiteProblem(path, f"number too large for float64: {_short(value)}")
        return SiteProblem(path, f"expected {expected}, got {_json_type(value)} {_short(value)}")
    if etype == "finite_number":
        return SiteProblem(path, f"must be a finite number, got {_short(value)}")
    if etype == "greater_than":
        return SiteProblem(path, f"must be > {ctx.get('gt', 0):g}, got {_short(value)}")
    if etype in ("greater_than_equal", "less_than_equal"):
        return SiteProblem(path, f"{_range_of(loc, kind_of)}, got {_short(value)}")
    if etype == "string_too_short":
        return SiteProblem(path, "must not be empty")
    if etype == "string_too_long":
        return SiteProblem(
            path, f"at most {ctx.get('max_length')} characters, got {len(str(value))}"
        )
    if etype == "string_pattern_mismatch":
        return SiteProblem(
            path, f"must be one line without leading or trailing whitespace, got {_short(value)}"
        )
    if etype == "too_short":
        if loc == ["outline"]:
            return SiteProblem(path, f"needs at least 3 vertices, got {ctx.get('actual_length')}")
        if loc == ["reference_points"]:
            return SiteProblem(path, _too_few_refs(ctx.get("actual_length")))
        return SiteProblem(path, f"expected [x, y], got {ctx.get('actual_length')} item(s)")
    if etype == "too_long":
        if len(loc) == 1 and loc[0] in _MAX_ITEMS:
            return SiteProblem(path, _too_many(str(loc[0]), ctx.get("actual_length")))
        return SiteProblem(path, f"expected [x, y], got {ctx.get('actual_length')} items")
    return SiteProblem(path, error["msg"])


def _too_few_refs(n: object) -> str:
    return (
        f"needs at least {limits.MIN_REFERENCE_POINTS} reference points (to position and to "
        f"calibrate), got {n}"
    )


def _too_many(section: str, n: object) -> str:
    return f"at most {_MAX_ITEMS[section]} items (documented limit), got {n}"


def _range_of(loc: Sequence[int | str], kind_of: str | None) -> str:
    """The documented range of the number at ``loc`` (a bound was violated)."""
    name = str(loc[-1]) if loc and isinstance(loc[-1], str) else ""
    if name == "width_mm":
        lo, hi, unit = limits.MIN_PLATE_WIDTH_MM, limits.MAX_PLATE_WIDTH_MM, "mm"
    elif name == "radius_mm":
        lo, hi, unit = limits.MIN_POLE_RADIUS_MM, limits.MAX_POLE_RADIUS_MM, "mm"
    elif name in ("facing_deg", "heading_deg"):
        lo, hi, unit = -limits.MAX_ANGLE_DEG, limits.MAX_ANGLE_DEG, "deg"
    else:
        lo, hi, unit = -limits.MAX_COORDINATE_MM, limits.MAX_COORDINATE_MM, "mm"
    return f"must be within [{lo:g}, {hi:g}] {unit} (documented limit)"


def _finite(value: object) -> float | None:
    """The value as a finite float if it is a (non-bool) finite number, else None."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        f = float(value)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def _xy(item: object) -> tuple[float, float] | None:
    if not isinstance(item, Mapping):
        return None
    x, y = _finite(item.get("x")), _finite(item.get("y"))
    return None if x is None or y is None else (x, y)


def _vertices(outline: object) -> list[tuple[float, float]] | None:
    """The outline's vertices if it is well-formed enough for geometry (pass 2), else None."""
    if not isinstance(outline, list) or len(outline) < 3:
        return None
    out: list[tuple[float, float]] = []
    for vertex in outline:
        if not isinstance(vertex, list) or len(vertex) != 2:
            return None
        x, y = _finite(vertex[0]), _finite(vertex[1])
        if x is None or y is None:
            return None
        out.append((x, y))
    return out


_ID_LISTS: Final = ("reference_points", "nodes", "calibration_points")
_MAX_ITEMS: Final[dict[str, int]] = {
    "outline": limits.MAX_OUTLINE_VERTICES,
    "reference_points": limits.MAX_REFERENCE_POINTS,
    "nodes": limits.MAX_NODES,
    "calibration_points": limits.MAX_CALIBRATION_POINTS,
}


def _size_problems(data: Mapping[Any, Any]) -> list[SiteProblem]:
    """The list-length limits, checked before anything is validated or built: a list over
    its limit is the only problem reported (its items are not looked at)."""
    out: list[SiteProblem] = []
    for section, most in _MAX_ITEMS.items():
        items = data.get(section)
        if isinstance(items, Sized) and not isinstance(items, str | bytes) and len(items) > most:
            out.append(SiteProblem(section, _too_many(section, len(items))))
    return out


def _in_range(xy: tuple[float, float] | None) -> tuple[float, float] | None:
    if xy is None or max(abs(xy[0]), abs(xy[1])) > limits.MAX_COORDINATE_MM:
        return None
    return xy


def _reference_problems(items: object) -> list[SiteProblem]:
    """Degenerate reference geometry: coincident or overlapping references, all collinear.

    Pairwise, O(n**2) in the references: bounded by :data:`limits.MAX_REFERENCE_POINTS`.
    """
    if not isinstance(items, list) or len(items) > limits.MAX_REFERENCE_POINTS:
        return []
    refs: list[tuple[int, float, float, float]] = []  # (index, x, y, pole radius or 0)
    for i, item in enumerate(items):
        xy = _in_range(_xy(item))
        if xy is None:
            return []  # pass 1 reports it; the geometry of the rest would mislead
        radius = _finite(item.get("radius_mm")) if item.get("kind") == "pole" else None
        refs.append((i, xy[0], xy[1], radius or 0.0))
    problems: list[SiteProblem] = []
    for a in range(len(refs)):
        i, xi, yi, ri = refs[a]
        for j, xj, yj, rj in refs[:a]:
            d = math.hypot(xi - xj, yi - yj)
            if d < limits.MIN_REFERENCE_SEPARATION_MM:
                problems.append(
                    SiteProblem(
                        f"reference_points[{i}]",
                        f"coincides with reference_points[{j}] ({d:.1f} mm apart; at least "
                        f"{limits.MIN_REFERENCE_SEPARATION_MM:g} mm)",
                    )
                )
                break
            if ri > 0 and rj > 0 and d < ri + rj:
                problems.append(
                    SiteProblem(
                        f"reference_points[{i}]",
                        f"pole overlaps the pole reference_points[{j}] (axes {d:.1f} mm "
                        f"apart, radii {ri:g} + {rj:g} mm)",
                    )
                )
                break
    if len(refs) >= limits.MIN_REFERENCE_POINTS and not problems:
        width = point_set_width([(x, y) for _, x, y, _ in refs])
        if width < limits.MIN_REFERENCE_SPREAD_MM:
            problems.append(
                SiteProblem(
                    "reference_points",
                    f"all lie within {width:.1f} mm of one straight line: positions on "
                    f"either side of it fit the same ranges (need a spread of at least "
                    f"{limits.MIN_REFERENCE_SPREAD_MM:g} mm)",
                )
            )
    return problems


def _cross_field_problems(data: Mapping[Any, Any]) -> list[SiteProblem]:
    """Pass 2 on the raw document: duplicate ids, outline simplicity, containment."""
    problems: list[SiteProblem] = []
    for section in _ID_LISTS:
        items = data.get(section)
        if not isinstance(items, list):
            continue
        first: dict[str, int] = {}
        for i, item in enumerate(items):
            ident = item.get("id") if isinstance(item, Mapping) else None
            if not isinstance(ident, str) or not ident:
                continue
            if ident in first:
                problems.append(
                    SiteProblem(
                        f"{section}[{i}].id",
                        f"duplicate id {ident!r} (first used by {section}[{first[ident]}])",
                    )
                )
            else:
                first[ident] = i
    problems.extend(_reference_problems(data.get("reference_points")))
    vertices = _vertices(data.get("outline"))
    if vertices is None or any(_in_range(v) is None for v in vertices):
        return problems
    defects = polygon_defects(vertices)
    problems.extend(SiteProblem("outline", d) for d in defects)
    if defects:
        return problems  # inside/outside is undefined for a non-simple polygon
    points: list[tuple[str, tuple[float, float]]] = []
    for section in ("reference_points", "calibration_points"):
        items = data.get(section)
        if isinstance(items, list):
            for i, item in enumerate(items):
                xy = _in_range(_xy(item))
                if xy is not None:
                    points.append((f"{section}[{i}]", xy))
    nodes = data.get("nodes")
    if isinstance(nodes, list):
        for i, node in enumerate(nodes):
            xy = _in_range(_xy(node.get("initial"))) if isinstance(node, Mapping) else None
            if xy is not None:
                points.append((f"nodes[{i}].initial", xy))
    if points:
        outside = distance_outside_polygon([xy for _, xy in points], vertices)
        for (path, (x, y)), dist in zip(points, outside.tolist(), strict=True):
            if dist > OUTLINE_TOLERANCE_MM:
                problems.append(
                    SiteProblem(
                        path,
                        f"({x:g}, {y:g}) lies {dist:.1f} mm outside the outline "
                        f"(tolerance {OUTLINE_TOLERANCE_MM:g} mm)",
                    )
                )
    return problems


def _validate(data: object) -> tuple[SiteDocument | None, list[SiteProblem]]:
    if not isinstance(data, Mapping):
        return None, [SiteProblem(ROOT, f"expected an object, got {_json_type(data)}")]
    raw = dict(data)
    problems = _size_problems(raw)
    if problems:
        return None, problems
    document: SiteDocument | None = None
    try:
        document = SiteDocument.model_validate(raw)
    except ValidationError as exc:
        problems.extend(_problem_from_error(e) for e in exc.errors(include_url=False))
    problems.extend(_cross_field_problems(raw))
    return (document if not problems else None), problems


def site_document_problems(data: object) -> list[SiteProblem]:
    """Every problem in a site document (parsed JSON/YAML), ``[]`` when it is valid."""
    return _validate(data)[1]


def _to_site(doc: SiteDocument) -> Site:
    refs = tuple(
        ReferencePoint(
            id=r.id, x=r.x, y=r.y, kind="plate", facing_deg=r.facing_deg, width_mm=r.width_mm
        )
        if isinstance(r, PlateDoc)
        else ReferencePoint(id=r.id, x=r.x, y=r.y, kind="pole", radius_mm=r.radius_mm)
        for r in doc.reference_points
    )
    nodes = tuple(
        NodeConfig(
            id=n.id,
            heading_deg=n.heading_deg,
            initial=None if n.initial is None else InitialPose(x=n.initial.x, y=n.initial.y),
        )
        for n in doc.nodes
    )
    return Site(
        name=doc.name,
        reference_points=refs,
        outline=None if doc.outline is None else tuple((v[0], v[1]) for v in doc.outline),
        nodes=nodes,
        calibration_points=tuple(
            CalibrationPoint(id=c.id, x=c.x, y=c.y) for c in doc.calibration_points
        ),
    )


def _raise(problems: Sequence[SiteProblem], context: str | None = None) -> NoReturn:
    lines = [str(p) for p in problems[: limits.MAX_PROBLEMS]]
    if len(problems) > limits.MAX_PROBLEMS:
        lines.append(f"{ROOT}: ... and {len(problems) - limits.MAX_PROBLEMS} more problems")
    if context is not None:
        lines.insert(0, f"{context}: invalid site document")
    raise SiteError("\n".join(lines))


def parse_site(data: Mapping[str, Any]) -> Site:
    """Validate a parsed site document (a JSON/YAML object) and build the :class:`Site`.

    Raises :class:`SiteError` listing every problem, one ``path: message`` per line.
    Any input (not only mappings) yields a Site or a SiteError, never another exception.
    """
    document, problems = _validate(data)
    if document is None:
        _raise(problems)
    return _to_site(document)


# --------------------------------------------------------------------------- text and files


def _json_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` that rejects duplicate keys (json keeps the last silently)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r} in an object")
        out[key] = value
    return out


class _StrictYamlLoader(yaml.SafeLoader):
    """Safe loader that rejects duplicate mapping keys (PyYAML keeps the last silently) and
    aliases: ``*name`` shares a node, so a 1 KB document of nested aliases stands for 10**9
    values (a "billion laughs"), and every walk over it (validation, an error message's
    repr) would take that long. A site document never needs one."""

    def compose_node(self, parent: yaml.Node | None, index: int) -> yaml.Node | None:
        if self.check_event(yaml.events.AliasEvent):
            event = self.peek_event()  # type: ignore[no-untyped-call]
            raise yaml.composer.ComposerError(
                None,
                None,
                "aliases (*name) are not allowed in a site document",
                event.start_mark,
            )
        return super().compose_node(parent, index)


def _construct_strict_mapping(loader: yaml.SafeLoader, node: yaml.Node) -> dict[Any, Any]:
    if not isinstance(node, yaml.MappingNode):  # pragma: no cover - tag resolution guarantees it
        raise yaml.constructor.ConstructorError(None, None, "expected a mapping", node.start_mark)
    loader.flatten_mapping(node)
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            duplicate = key in out
        except TypeError:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping",
                node.start_mark,
                "found an unhashable key",
                key_node.start_mark,
            ) from None
        if duplicate:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping",
                node.start_mark,
                f"found duplicate key {key!r}",
                key_node.start_mark,
            )
        out[key] = loader.construct_object(value_node, deep=True)
    return out


_StrictYamlLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_strict_mapping
)


def _decode(text: str, fmt: DocumentFormat, source: str) -> object:
    if fmt == "json":
        try:
            return json.loads(text, object_pairs_hook=_json_object)
        except json.JSONDecodeError as exc:
            raise SiteError(
                f"{source}: line {exc.lineno}, column {exc.colno}: invalid JSON: {exc.msg}"
            ) from exc
        except (ValueError, RecursionError) as exc:
            raise SiteError(f"{source}: invalid JSON: {exc}") from exc
    try:
        # A SafeLoader subclass: no arbitrary Python objects.
        return yaml.load(text, Loader=_StrictYamlLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = "" if mark is None else f"line {mark.line + 1}, column {mark.column + 1}: "
        what = " ".join(str(m) for m in (exc.context, exc.problem) if m)
        raise SiteError(f"{source}: {where}invalid YAML: {what}") from exc
    except (yaml.YAMLError, RecursionError, ValueError, TypeError, OverflowError) as exc:
        # ValueError: an integer of more digits than Python converts (sys.int_info).
        raise SiteError(f"{source}: invalid YAML: {exc}") from exc


def _sniff(text: str) -> DocumentFormat:
    return "json" if text.lstrip().startswith(("{", "[")) else "yaml"


def loads_site(text: str, fmt: DocumentFormat | None = None, *, source: str = "<text>") -> Site:
    """Parse site document text (``fmt`` None: JSON if it starts with ``{``, else YAML).

    ``source`` names the text in error messages (load_site passes the file path).
    """
    # Characters <= bytes <= 4 characters: encode only when the count cannot decide.
    if len(text) > limits.MAX_SITE_DOCUMENT_BYTES or (
        4 * len(text) > limits.MAX_SITE_DOCUMENT_BYTES
        and len(text.encode("utf-8", "surrogatepass")) > limits.MAX_SITE_DOCUMENT_BYTES
    ):
        raise SiteError(_too_large(source))
    chosen = _sniff(text) if fmt is None else fmt
    if chosen not in ("json", "yaml"):
        raise SiteError(f"{source}: unknown site document format {chosen!r} (json or yaml)")
    data = _decode(text, chosen, source)
    document, problems = _validate(data)
    if document is None:
        _raise(problems, context=source)
    return _to_site(document)


def _too_large(source: str, size: int | None = None) -> str:
    got = "" if size is None else f" ({size} bytes)"
    return (
        f"{source}: too large{got}: a site document is at most "
        f"{limits.MAX_SITE_DOCUMENT_BYTES} bytes (documented limit)"
    )


def parse_site_bytes(
    data: bytes, fmt: DocumentFormat | None = None, *, source: str = "<bytes>"
) -> Site:
    """A site document's bytes (UTF-8, BOM allowed; JSON or YAML as :func:`loads_site`)
    -> :class:`Site`. The entry point for documents from outside (the gateway's REST body,
    the fuzz script): any bytes give a Site or a :class:`SiteError`, never another
    exception, at a cost bounded by :data:`limits.MAX_SITE_DOCUMENT_BYTES`."""
    if len(data) > limits.MAX_SITE_DOCUMENT_BYTES:
        raise SiteError(_too_large(source, len(data)))
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SiteError(f"{source}: not UTF-8 text (byte {exc.start})") from exc
    return loads_site(text, fmt, source=source)


_SUFFIX_FORMATS: Final[dict[str, DocumentFormat]] = {
    ".json": "json",
    ".yaml": "yaml",
    ".yml": "yaml",
}


def load_site(path: str | Path) -> Site:
    """Read a site document file: ``.json``, ``.yaml`` or ``.yml`` (UTF-8, BOM allowed)."""
    p = Path(path)
    fmt = _SUFFIX_FORMATS.get(p.suffix.lower())
    if fmt is None:
        raise SiteError(f"{p}: unknown site document extension {p.suffix!r} (.json, .yaml, .yml)")
    try:
        with p.open("rb") as f:
            # One byte beyond the limit tells a file over it without reading all of it.
            data = f.read(limits.MAX_SITE_DOCUMENT_BYTES + 1)
    except OSError as exc:
        raise SiteError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    if len(data) > limits.MAX_SITE_DOCUMENT_BYTES:
        raise SiteError(_too_large(str(p)))
    return parse_site_bytes(data, fmt, source=str(p))


# --------------------------------------------------------------------------- writing


def _number(value: float) -> float | int:
    # Surveyed coordinates are mostly whole mm: write 2600, not 2600.0. Only below 2**53,
    # where the int converts back to the same float.
    if value.is_integer() and abs(value) < 2**53:
        return int(value)
    return value


def site_to_document(site: Site) -> dict[str, Any]:
    """The site as a document (JSON-ready dict) that :func:`parse_site` turns back into it.

    Optional fields that are None are omitted. Raises :class:`SiteError` when the site
    cannot be a valid document (e.g. a plate without ``facing_deg``, duplicate ids).
    """
    doc: dict[str, Any] = {"name": site.name}
    if site.outline is not None:
        doc["outline"] = [[_number(x), _number(y)] for x, y in site.outline]
    refs: list[dict[str, Any]] = []
    for r in site.reference_points:
        ref: dict[str, Any] = {"id": r.id, "kind": r.kind, "x": _number(r.x), "y": _number(r.y)}
        if r.kind == "plate":
            if r.facing_deg is not None:
                ref["facing_deg"] = _number(r.facing_deg)
            if r.width_mm is not None:
                ref["width_mm"] = _number(r.width_mm)
        elif r.radius_mm is not None:
            ref["radius_mm"] = _number(r.radius_mm)
        refs.append(ref)
    doc["reference_points"] = refs
    nodes: list[dict[str, Any]] = []
    for n in site.nodes:
        node: dict[str, Any] = {"id": n.id}
        if n.heading_deg is not None:
            node["heading_deg"] = _number(n.heading_deg)
        if n.initial is not None:
            node["initial"] = {"x": _number(n.initial.x), "y": _number(n.initial.y)}
        nodes.append(node)
    doc["nodes"] = nodes
    doc["calibration_points"] = [
        {"id": c.id, "x": _number(c.x), "y": _number(c.y)} for c in site.calibration_points
    ]
    problems = site_document_problems(doc)
    if problems:
        _raise(problems, context=f"site {site.name!r}")
    return doc


# --------------------------------------------------------------------------- command line


def _count(n: int, what: str) -> str:
    return f"{n} {what}" if n == 1 else f"{n} {what}s"


def main(argv: Sequence[str] | None = None) -> int:
    """``--schema`` prints the JSON Schema; otherwise check each FILE (exit 2 on problems)."""
    parser = argparse.ArgumentParser(
        prog="python -m lidar_ips.site_document",
        description="Print the site document JSON Schema, or check site documents.",
    )
    parser.add_argument("--schema", action="store_true", help="print the JSON Schema")
    parser.add_argument("files", nargs="*", type=Path, help="site documents to check")
    args = parser.parse_args(argv)
    if args.schema:
        sys.stdout.write(site_json_schema_text())
        return 0
    if not args.files:
        parser.error("give --schema or at least one FILE")
    status = 0
    for path in args.files:
        try:
            site = load_site(path)
        except SiteError as exc:
            print(exc, file=sys.stderr)
            status = 2
            continue
        counts = ", ".join(
            _count(n, what)
            for n, what in (
                (len(site.reference_points), "reference point"),
                (len(site.nodes), "node"),
                (len(site.calibration_points), "calibration point"),
            )
        )
        print(f"{path}: ok ({counts})")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
