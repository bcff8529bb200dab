"""Tests for lidar_ips.site_document: the JSON/YAML site document and its JSON Schema."""

from __future__ import annotations

import contextlib
import copy
import json
import math
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from lidar_ips.core import limits
from lidar_ips.core.limits import (
    MAX_ANGLE_DEG,
    MAX_CALIBRATION_POINTS,
    MAX_COORDINATE_MM,
    MAX_NODES,
    MAX_OUTLINE_VERTICES,
    MAX_PLATE_WIDTH_MM,
    MAX_POLE_RADIUS_MM,
    MAX_PROBLEMS,
    MAX_REFERENCE_POINTS,
    MAX_SITE_DOCUMENT_BYTES,
    MIN_PLATE_WIDTH_MM,
    MIN_POLE_RADIUS_MM,
    MIN_REFERENCE_POINTS,
    MIN_REFERENCE_SEPARATION_MM,
    MIN_REFERENCE_SPREAD_MM,
)
from lidar_ips.core.site import Site, point_set_width
from lidar_ips.errors import SiteError
from lidar_ips.site_document import (
    OUTLINE_TOLERANCE_MM,
    SiteProblem,
    load_site,
    loads_site,
    main,
    parse_site,
    parse_site_bytes,
    site_document_problems,
    site_json_schema,
    site_json_schema_text,
    site_to_document,
)

ROOT = Path(__file__).resolve().parent.parent
SCHEMA_FILE = ROOT / "docs" / "site.schema.json"
EXAMPLE_JSON = ROOT / "examples" / "paper-room.site.json"
EXAMPLE_YAML = ROOT / "examples" / "paper-room.site.yaml"

Doc = dict[str, Any]


def paper_doc() -> Doc:
    """The paper's room (a fresh copy each call, for tests to mutate)."""
    return {
        "name": "room-209",
        "outline": [[0, 0], [5970, 0], [5970, 7647], [0, 7647]],
        "reference_points": [
            {"id": "A", "x": 0, "y": 1406, "kind": "plate", "facing_deg": 0, "width_mm": 160},
            {"id": "B", "x": 2536, "y": 7647, "kind": "plate", "facing_deg": 270},
            {"id": "P", "x": 5000, "y": 5000, "kind": "pole", "radius_mm": 40.5},
        ],
        "nodes": [{"id": "cart-1", "heading_deg": 90, "initial": {"x": 2600, "y": 3000}}],
        "calibration_points": [
            {"id": "M", "x": 2603, "y": 3058},
            {"id": "N", "x": 1764.5, "y": 3035},
        ],
    }


def problems_of(doc: object) -> list[str]:
    """The lines of the SiteError parse_site raises (fails the test when it does not)."""
    with pytest.raises(SiteError) as info:
        parse_site(doc)  # type: ignore[arg-type]
    return str(info.value).splitlines()


def assert_problem(doc: object, path: str, fragment: str) -> None:
    lines = problems_of(doc)
    hits = [line for line in lines if line.startswith(f"{path}: ") and fragment in line]
    assert hits, f"no '{path}: ...{fragment}...' in:\n" + "\n".join(lines)


# --------------------------------------------------------------------------- accepted


def test_paper_document_parses_to_the_site() -> None:
    site = parse_site(paper_doc())
    assert site.name == "room-209"
    assert site.outline == ((0.0, 0.0), (5970.0, 0.0), (5970.0, 7647.0), (0.0, 7647.0))
    a, b, p = site.reference_points
    assert (a.id, a.kind, a.x, a.y, a.facing_deg, a.width_mm) == ("A", "plate", 0, 1406, 0, 160)
    assert b.width_mm is None and b.plate_width_mm == 160.0
    assert (p.kind, p.radius_mm, p.facing_deg, p.width_mm) == ("pole", 40.5, None, None)
    assert all(isinstance(v, float) for v in (a.x, a.y, p.radius_mm))
    (node,) = site.nodes
    assert node.heading_deg == 90.0 and node.initial is not None
    assert (node.initial.x, node.initial.y) == (2600.0, 3000.0)
    assert [c.id for c in site.calibration_points] == ["M", "N"]


THREE_REFS: list[Doc] = [
    {"id": "A", "kind": "plate", "x": 1e6, "y": -5, "facing_deg": 720.5},
    {"id": "B", "kind": "pole", "x": 0, "y": 0, "radius_mm": 5},
    {"id": "C", "kind": "plate", "x": 0, "y": 3000, "facing_deg": 0, "width_mm": 20},
]


def test_minimal_document_without_optional_parts() -> None:
    doc = {"name": "r", "reference_points": copy.deepcopy(THREE_REFS)}
    site = parse_site(doc)
    assert site.outline is None and site.nodes == () and site.calibration_points == ()
    assert site.reference_points[0].facing_deg == 720.5  # kept as given, not normalised
    assert parse_site(doc | {"nodes": []}).nodes == ()
    assert parse_site(doc | {"nodes": [{"id": "n"}]}).nodes[0].heading_deg is None


def test_points_on_or_within_tolerance_of_the_outline_are_accepted() -> None:
    doc = paper_doc()
    doc["reference_points"][0]["x"] = -OUTLINE_TOLERANCE_MM  # exactly at the tolerance
    doc["reference_points"][1]["y"] = 7647.9
    doc["calibration_points"][0].update(x=0, y=0)  # a corner
    doc["nodes"][0]["initial"] = {"x": 5970, "y": 100}  # on a wall
    parse_site(doc)


def test_schema_key_is_allowed_and_ignored() -> None:
    doc = paper_doc() | {"$schema": "../docs/site.schema.json"}
    assert parse_site(doc) == parse_site(paper_doc())


# --------------------------------------------------------------------------- rejection rules

Mutation = Callable[[Doc], None]


def _set(path: tuple[Any, ...], value: Any) -> Mutation:
    def mutate(doc: Doc) -> None:
        target: Any = doc
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return mutate


def _delete(path: tuple[Any, ...]) -> Mutation:
    def mutate(doc: Doc) -> None:
        target: Any = doc
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return mutate


REJECTIONS: list[tuple[str, Mutation, str, str]] = [
    # unknown fields, anywhere
    ("unknown top", _set(("colour",), "red"), "colour", "unknown field"),
    (
        "unknown ref",
        _set(("reference_points", 0, "z"), 1),
        "reference_points[0].z",
        "unknown field",
    ),
    (
        "unknown pole",
        _set(("reference_points", 2, "h"), 1),
        "reference_points[2].h",
        "unknown field",
    ),
    ("unknown node", _set(("nodes", 0, "speed"), 1), "nodes[0].speed", "unknown field"),
    (
        "unknown initial",
        _set(("nodes", 0, "initial", "heading_deg"), 1),
        "nodes[0].initial.heading_deg",
        "unknown field",
    ),
    (
        "unknown cal",
        _set(("calibration_points", 1, "z"), 0),
        "calibration_points[1].z",
        "unknown field",
    ),
    ("odd key", _set(("nodes", 0, "a\nb"), 1), 'nodes[0]["a\\nb"]', "unknown field"),
    ("non-string key", _set(("nodes", 0, 7), 0), "nodes[0]", "keys must be strings"),
    # duplicate ids
    (
        "dup ref",
        _set(("reference_points", 2, "id"), "A"),
        "reference_points[2].id",
        "duplicate id 'A' (first used by reference_points[0])",
    ),
    (
        "dup node",
        lambda d: d["nodes"].append({"id": "cart-1"}),
        "nodes[1].id",
        "duplicate id 'cart-1'",
    ),
    (
        "dup cal",
        _set(("calibration_points", 1, "id"), "M"),
        "calibration_points[1].id",
        "duplicate id 'M'",
    ),
    # non-finite numbers
    ("nan x", _set(("reference_points", 0, "x"), math.nan), "reference_points[0].x", "finite"),
    ("inf y", _set(("calibration_points", 0, "y"), math.inf), "calibration_points[0].y", "finite"),
    (
        "-inf facing",
        _set(("reference_points", 1, "facing_deg"), -math.inf),
        "reference_points[1].facing_deg",
        "finite",
    ),
    ("nan heading", _set(("nodes", 0, "heading_deg"), math.nan), "nodes[0].heading_deg", "finite"),
    ("nan initial", _set(("nodes", 0, "initial", "x"), math.nan), "nodes[0].initial.x", "finite"),
    ("inf outline", _set(("outline", 2, 1), math.inf), "outline[2][1]", "finite"),
    (
        "nan radius",
        _set(("reference_points", 2, "radius_mm"), math.nan),
        "reference_points[2].radius_mm",
        "finite",
    ),
    ("huge int", _set(("reference_points", 0, "y"), 10**400), "reference_points[0].y", "too large"),
    # strict types
    (
        "bool y",
        _set(("reference_points", 0, "y"), False),
        "reference_points[0].y",
        "expected a number, got boolean False",
    ),
    (
        "bool heading",
        _set(("nodes", 0, "heading_deg"), True),
        "nodes[0].heading_deg",
        "expected a number",
    ),
    ("bool vertex", _set(("outline", 0, 0), True), "outline[0][0]", "expected a number"),
    (
        "str x",
        _set(("calibration_points", 0, "x"), "2603"),
        "calibration_points[0].x",
        "expected a number, got string",
    ),
    (
        "int id",
        _set(("reference_points", 0, "id"), 1),
        "reference_points[0].id",
        "expected a string",
    ),
    ("list name", _set(("name",), ["r"]), "name", "expected a string"),
    ("tuple vertex", _set(("outline", 1), (5970, 0)), "outline[1]", "expected an array"),
    (
        "ref not object",
        _set(("reference_points", 1), "B"),
        "reference_points[1]",
        "expected an object",
    ),
    (
        "initial not object",
        _set(("nodes", 0, "initial"), [1, 2]),
        "nodes[0].initial",
        "expected an object",
    ),
    ("refs not list", _set(("reference_points",), {}), "reference_points", "expected an array"),
    (
        "null heading",
        _set(("nodes", 0, "heading_deg"), None),
        "nodes[0].heading_deg",
        "must not be null",
    ),
    ("null outline", _set(("outline",), None), "outline", "must not be null"),
    (
        "null width",
        _set(("reference_points", 0, "width_mm"), None),
        "reference_points[0].width_mm",
        "must not be null",
    ),
    # ids
    (
        "empty id",
        _set(("reference_points", 1, "id"), ""),
        "reference_points[1].id",
        "must not be empty",
    ),
    ("empty node id", _set(("nodes", 0, "id"), ""), "nodes[0].id", "must not be empty"),
    ("empty name", _set(("name",), ""), "name", "must not be empty"),
    (
        "blank id",
        _set(("calibration_points", 0, "id"), " M"),
        "calibration_points[0].id",
        "whitespace",
    ),
    (
        "two-line id",
        _set(("calibration_points", 0, "id"), "M\nN"),
        "calibration_points[0].id",
        "one line",
    ),
    # sizes
    (
        "zero radius",
        _set(("reference_points", 2, "radius_mm"), 0),
        "reference_points[2].radius_mm",
        "must be within [5, 2000] mm (documented limit), got 0",
    ),
    (
        "neg radius",
        _set(("reference_points", 2, "radius_mm"), -1.5),
        "reference_points[2].radius_mm",
        "must be within [5, 2000] mm (documented limit), got -1.5",
    ),
    (
        "zero width",
        _set(("reference_points", 0, "width_mm"), 0.0),
        "reference_points[0].width_mm",
        "must be within [20, 5000] mm (documented limit), got 0.0",
    ),
    # kinds
    (
        "plate radius",
        _set(("reference_points", 0, "radius_mm"), 10),
        "reference_points[0].radius_mm",
        "not allowed for kind 'plate'",
    ),
    (
        "pole facing",
        _set(("reference_points", 2, "facing_deg"), 0),
        "reference_points[2].facing_deg",
        "not allowed for kind 'pole'",
    ),
    (
        "pole width",
        _set(("reference_points", 2, "width_mm"), 10),
        "reference_points[2].width_mm",
        "not allowed for kind 'pole'",
    ),
    (
        "pole no radius",
        _delete(("reference_points", 2, "radius_mm")),
        "reference_points[2].radius_mm",
        "required field missing",
    ),
    (
        "plate no facing",
        _delete(("reference_points", 1, "facing_deg")),
        "reference_points[1].facing_deg",
        "required",
    ),
    (
        "no kind",
        _delete(("reference_points", 1, "kind")),
        "reference_points[1].kind",
        "required: 'plate' or 'pole'",
    ),
    (
        "bad kind",
        _set(("reference_points", 1, "kind"), "disc"),
        "reference_points[1].kind",
        "must be 'plate' or 'pole', got 'disc'",
    ),
    ("no x", _delete(("calibration_points", 0, "x")), "calibration_points[0].x", "required"),
    ("no ref id", _delete(("reference_points", 0, "id")), "reference_points[0].id", "required"),
    ("no name", _delete(("name",)), "name", "required"),
    ("no refs", _delete(("reference_points",)), "reference_points", "required"),
    # outline
    (
        "2 vertices",
        _set(("outline",), [[0, 0], [1, 0]]),
        "outline",
        "needs at least 3 vertices, got 2",
    ),
    (
        "3-number vertex",
        _set(("outline", 1), [5970, 0, 0]),
        "outline[1]",
        "expected [x, y], got 3 items",
    ),
    ("1-number vertex", _set(("outline", 1), [5970]), "outline[1]", "expected [x, y], got 1 item"),
    ("zero edge", lambda d: d["outline"].insert(1, [0, 0]), "outline", "edge 0 has zero length"),
    (
        "bow tie",
        _set(("outline",), [[0, 0], [5970, 7647], [5970, 0], [0, 7647]]),
        "outline",
        "edges 0 and 2 intersect",
    ),
    # containment
    (
        "ref outside",
        _set(("reference_points", 2, "x"), 6100),
        "reference_points[2]",
        "(6100, 5000) lies 130.0 mm outside the outline",
    ),
    (
        "plate off wall",
        _set(("reference_points", 0, "x"), -1.5),
        "reference_points[0]",
        "1.5 mm outside",
    ),
    (
        "cal outside",
        _set(("calibration_points", 1, "y"), -20),
        "calibration_points[1]",
        "20.0 mm outside",
    ),
    (
        "initial outside",
        _set(("nodes", 0, "initial"), {"x": 9000, "y": 9000}),
        "nodes[0].initial",
        "outside the outline",
    ),
]


@pytest.mark.parametrize(
    ("mutate", "path", "fragment"),
    [pytest.param(m, p, f, id=name) for name, m, p, f in REJECTIONS],
)
def test_rejections_name_the_field(mutate: Mutation, path: str, fragment: str) -> None:
    doc = paper_doc()
    mutate(doc)
    assert_problem(doc, path, fragment)


@pytest.mark.parametrize("data", [[], None, "site", 3, True])
def test_a_document_must_be_an_object(data: object) -> None:
    assert problems_of(data) == [f"document: expected an object, got {_json_name(data)}"]


def _json_name(value: object) -> str:
    return {list: "array", type(None): "null", str: "string", int: "number", bool: "boolean"}[
        type(value)
    ]


def test_every_problem_is_listed_one_per_line() -> None:
    doc = paper_doc()
    doc["extra"] = 1
    doc["reference_points"][0]["y"] = False
    doc["reference_points"][2]["id"] = "A"
    doc["nodes"][0]["initial"]["x"] = -100
    doc["calibration_points"][0]["x"] = math.nan
    lines = problems_of(doc)
    assert lines == [
        "reference_points[0].y: expected a number, got boolean False",
        "calibration_points[0].x: must be a finite number, got nan",
        "extra: unknown field",
        "reference_points[2].id: duplicate id 'A' (first used by reference_points[0])",
        "nodes[0].initial: (-100, 3000) lies 100.0 mm outside the outline (tolerance 1 mm)",
    ]
    assert site_document_problems(doc) == [SiteProblem(*line.split(": ", 1)) for line in lines]


def test_cross_field_checks_skip_unusable_parts() -> None:
    # A broken outline gives its own problem and no containment noise from points.
    doc = paper_doc()
    doc["outline"] = [[0, 0], [10, 0], [10, "10"]]
    assert problems_of(doc) == ["outline[2][1]: expected a number, got string '10'"]
    doc["outline"] = [[0, 0], [10, 10], [10, 0], [0, 10]]
    assert problems_of(doc) == ["outline: edges 0 and 2 intersect"]


def test_mapping_other_than_dict_is_accepted() -> None:
    from types import MappingProxyType

    assert parse_site(MappingProxyType(paper_doc())) == parse_site(paper_doc())


# --------------------------------------------------------------------------- files and text


def test_examples_json_and_yaml_are_the_same_site() -> None:
    from_json = load_site(EXAMPLE_JSON)
    from_yaml = load_site(str(EXAMPLE_YAML))
    assert from_json == from_yaml
    assert [r.id for r in from_json.reference_points] == ["A", "B", "C"]
    assert [(r.x, r.y, r.facing_deg, r.plate_width_mm) for r in from_json.reference_points] == [
        (0, 1406, 0, 160),
        (2536, 7647, 270, 160),
        (5970, 1406, 180, 160),
    ]
    assert [c.id for c in from_json.calibration_points] == list("DGHIJKLMN")
    assert from_json.calibration_point("M").xy.tolist() == [2603, 3058]
    assert from_json.node("cart-1").heading_deg == 90


def test_load_yml_extension_and_bom(tmp_path: Path) -> None:
    p = tmp_path / "room.yml"
    p.write_bytes(b"\xef\xbb\xbf" + EXAMPLE_YAML.read_bytes())
    assert load_site(p) == load_site(EXAMPLE_YAML)


def _load_error(tmp_path: Path, name: str, content: str | bytes) -> str:
    p = tmp_path / name
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content, encoding="utf-8")
    with pytest.raises(SiteError) as info:
        load_site(p)
    message = str(info.value)
    assert str(p) in message
    return message


def test_bad_json_names_line_and_column(tmp_path: Path) -> None:
    msg = _load_error(tmp_path, "s.json", '{"name": "r",\n  "reference_points": [,]}')
    assert "line 2, column 24: invalid JSON" in msg


def test_bad_yaml_names_line_and_column(tmp_path: Path) -> None:
    msg = _load_error(tmp_path, "s.yaml", "name: r\nreference_points: [\n  {id: A\n")
    assert "invalid YAML" in msg and "line 4, column 1" in msg


def test_duplicate_keys_are_rejected(tmp_path: Path) -> None:
    msg = _load_error(tmp_path, "s.json", '{"name": "r", "name": "s", "reference_points": []}')
    assert "duplicate key 'name'" in msg
    msg = _load_error(tmp_path, "s.yaml", "name: r\nreference_points: []\nname: s\n")
    assert "line 3, column 1" in msg and "duplicate key 'name'" in msg


def test_invalid_document_in_a_file_names_file_and_fields(tmp_path: Path) -> None:
    msg = _load_error(
        tmp_path, "s.yaml", "name: r\nreference_points:\n  - {id: A, kind: pole, x: 0, y: 0}\n"
    )
    assert msg.splitlines() == [
        f"{tmp_path / 's.yaml'}: invalid site document",
        "reference_points[0].radius_mm: required field missing",
    ]


@pytest.mark.parametrize(
    ("name", "content", "fragment"),
    [
        ("s.txt", "{}", "unknown site document extension '.txt'"),
        ("s.json", b"\xff\xfe{}", "not UTF-8"),
        ("s.yaml", "", "document: expected an object, got null"),
        ("s.yaml", "a: 1\n---\nb: 2\n", "invalid YAML"),
        ("s.yaml", "- 1\n", "document: expected an object, got array"),
        ("s.yaml", "name: r\nreference_points: []\n? [1, 2]\n: 3\n", "unhashable key"),
        ("s.yaml", "name: 2024-01-01\nreference_points: []\n", "name: expected a string, got date"),
        (
            "s.yaml",
            "name: r\nreference_points: &a [*a]\n",
            "line 2, column 23: invalid YAML: aliases",
        ),
        ("s.yaml", "name: r\nreference_points: !!python/object:os.system {}\n", "invalid YAML"),
        ("s.json", "[" * 100_000, "invalid JSON"),
    ],
)
def test_unreadable_documents(
    tmp_path: Path, name: str, content: str | bytes, fragment: str
) -> None:
    assert fragment in _load_error(tmp_path, name, content)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SiteError, match=r"cannot read"):
        load_site(tmp_path / "absent.json")


def test_loads_site_sniffs_or_takes_the_format() -> None:
    text_json = EXAMPLE_JSON.read_text(encoding="utf-8")
    text_yaml = EXAMPLE_YAML.read_text(encoding="utf-8")
    expected = load_site(EXAMPLE_JSON)
    assert loads_site(text_json) == expected
    assert loads_site(text_yaml) == expected
    assert loads_site(text_json, "yaml") == expected  # JSON is (nearly) YAML
    with pytest.raises(SiteError, match=r"^<text>: line 1, column 1: invalid JSON"):
        loads_site(text_yaml, "json")
    with pytest.raises(SiteError, match="unknown site document format 'toml'"):
        loads_site("", "toml")  # type: ignore[arg-type]


def test_examples_in_the_format_document_are_valid_and_agree() -> None:
    text = (ROOT / "docs" / "site-document.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```(json|yaml)\n(.*?)```", text, flags=re.DOTALL)
    sites = {fmt: loads_site(body, fmt) for fmt, body in blocks}
    assert set(sites) == {"json", "yaml"}
    assert sites["json"] == sites["yaml"]
    full = load_site(EXAMPLE_JSON)
    assert sites["json"].calibration_points == tuple(
        c for c in full.calibration_points if c.id in ("D", "M")
    )


# --------------------------------------------------------------------------- writing


def test_site_to_document_round_trips_the_example() -> None:
    site = load_site(EXAMPLE_JSON)
    doc = site_to_document(site)
    assert parse_site(doc) == site
    raw = json.loads(EXAMPLE_JSON.read_text(encoding="utf-8"))
    del raw["$schema"]
    assert doc == raw  # integral floats are written as integers, key order aside
    assert json.loads(json.dumps(doc)) == doc


def test_site_to_document_refuses_an_invalid_site() -> None:
    site = parse_site(paper_doc())
    plate = site.reference_points[0]
    from dataclasses import replace

    no_facing = replace(site, reference_points=(replace(plate, facing_deg=None),))
    with pytest.raises(
        SiteError, match=r"reference_points\[0\].facing_deg: required field missing"
    ):
        site_to_document(no_facing)
    twice = replace(site, reference_points=(plate, plate))
    with pytest.raises(SiteError, match=r"reference_points\[1\].id: duplicate id 'A'"):
        site_to_document(twice)


# --------------------------------------------------------------------------- published schema


def test_published_schema_is_up_to_date() -> None:
    published = SCHEMA_FILE.read_text(encoding="utf-8")
    assert json.loads(published) == site_json_schema(), (
        "docs/site.schema.json drifted; regenerate with "
        "`python -m lidar_ips.site_document --schema > docs/site.schema.json`"
    )
    assert published == site_json_schema_text()
    first_key = next(iter(json.loads(published)))
    assert first_key == "$comment" and "Generated by" in json.loads(published)[first_key]


def test_main_prints_the_schema_and_checks_files(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert main(["--schema"]) == 0
    assert capsys.readouterr().out == SCHEMA_FILE.read_text(encoding="utf-8")
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "r", "reference_points": [], "x": 1}', encoding="utf-8")
    assert main([str(EXAMPLE_JSON), str(bad)]) == 2
    out, err = capsys.readouterr()
    assert "paper-room.site.json: ok (3 reference points, 1 node, 9 calibration points)" in out
    assert "x: unknown field" in err


def _validator() -> Any:
    """A jsonschema validator of docs/site.schema.json (skips the test without jsonschema)."""
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema (check-jsonschema) absent")
    schema = json.loads(SCHEMA_FILE.read_text(encoding="utf-8"))
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_published_schema_accepts_the_examples() -> None:
    validator = _validator()
    validator.validate(json.loads(EXAMPLE_JSON.read_text(encoding="utf-8")))
    validator.validate(yaml.safe_load(EXAMPLE_YAML.read_text(encoding="utf-8")))
    validator.validate(paper_doc())


# Structural rejections that the published schema expresses too (duplicates, geometry and
# finiteness are beyond JSON Schema; the parser alone checks them).
SCHEMA_EXPRESSIBLE = [
    "unknown top", "unknown ref", "unknown pole", "unknown node", "unknown initial",
    "unknown cal", "odd key", "bool y", "bool heading", "bool vertex", "str x", "int id",
    "list name",
    "ref not object", "initial not object", "refs not list", "null heading", "null outline",
    "null width", "empty id", "empty node id", "empty name", "blank id", "two-line id",
    "zero radius", "neg radius", "zero width", "plate radius", "pole facing", "pole width",
    "pole no radius", "plate no facing", "no kind", "bad kind", "no x", "no ref id", "no name",
    "no refs", "2 vertices", "3-number vertex", "1-number vertex",
]  # fmt: skip


@pytest.mark.parametrize("name", SCHEMA_EXPRESSIBLE)
def test_published_schema_rejects_what_the_parser_rejects(name: str) -> None:
    (mutate,) = [m for n, m, _, _ in REJECTIONS if n == name]
    doc = paper_doc()
    mutate(doc)
    assert not _validator().is_valid(doc)
    with pytest.raises(SiteError):
        parse_site(doc)


def test_check_jsonschema_cli(tmp_path: Path) -> None:
    pytest.importorskip("check_jsonschema", reason="check-jsonschema not installed")
    bad = tmp_path / "bad.site.yaml"
    bad.write_text(
        "name: r\nreference_points:\n  - {id: A, kind: plate, x: 0, y: 0, radius_mm: 3}\n"
    )
    cmd = [sys.executable, "-m", "check_jsonschema", "--schemafile", str(SCHEMA_FILE)]
    ok = subprocess.run(
        [*cmd, str(EXAMPLE_JSON), str(EXAMPLE_YAML)], capture_output=True, text=True, check=False
    )
    assert ok.returncode == 0, ok.stdout + ok.stderr
    fail = subprocess.run([*cmd, str(bad)], capture_output=True, text=True, check=False)
    assert fail.returncode == 1, fail.stdout + fail.stderr


# --------------------------------------------------------------------------- properties

ID_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_.:/#é"
ids = st.builds(
    lambda head, mid, tail: head + mid + tail if mid or tail else head,
    st.sampled_from(ID_CHARS),
    st.text(alphabet=ID_CHARS + " ", max_size=6),
    st.sampled_from(ID_CHARS),
) | st.sampled_from(ID_CHARS)
coordinate = st.floats(-MAX_COORDINATE_MM, MAX_COORDINATE_MM) | st.integers(-(10**6), 10**6)
angle = st.floats(-MAX_ANGLE_DEG, MAX_ANGLE_DEG) | st.integers(-3600, 3600)
plate_width = st.floats(MIN_PLATE_WIDTH_MM, MAX_PLATE_WIDTH_MM) | st.integers(20, 5000)
pole_radius = st.floats(MIN_POLE_RADIUS_MM, MAX_POLE_RADIUS_MM) | st.integers(5, 2000)


def _geometry_ok(refs: list[Doc]) -> bool:
    """The references pass the validator's geometry rules (separation, overlap, spread)."""
    pts = [(float(r["x"]), float(r["y"])) for r in refs]
    for a in range(len(refs)):
        for b in range(a):
            d = math.dist(pts[a], pts[b])
            ra, rb = refs[a].get("radius_mm", 0), refs[b].get("radius_mm", 0)
            if d < MIN_REFERENCE_SEPARATION_MM or (ra and rb and d < ra + rb):
                return False
    return point_set_width(pts) >= MIN_REFERENCE_SPREAD_MM


Points = Callable[[], st.SearchStrategy[tuple[Any, Any]]]


@st.composite
def region(draw: st.DrawFn) -> tuple[list[list[Any]] | None, Points]:
    """An outline (or None) and a strategy for points inside or on it."""
    choice = draw(st.sampled_from(["none", "rectangle", "convex"]))
    if choice == "none":
        return None, lambda: st.tuples(coordinate, coordinate)
    if choice == "rectangle":
        # Integer rooms with points on the walls as often as inside (plates sit on walls).
        x0, y0 = draw(st.integers(-5000, 5000)), draw(st.integers(-5000, 5000))
        w, h = draw(st.integers(100, 20_000)), draw(st.integers(100, 20_000))
        outline = [[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]]
        xs = st.sampled_from([x0, x0 + w]) | st.integers(x0, x0 + w) | st.floats(x0, x0 + w)
        ys = st.sampled_from([y0, y0 + h]) | st.integers(y0, y0 + h) | st.floats(y0, y0 + h)
        return outline, lambda: st.tuples(xs, ys)
    n = draw(st.integers(3, 9))
    gaps = np.asarray(draw(st.lists(st.floats(1.0, 10.0), min_size=n, max_size=n)))
    theta = np.cumsum(gaps / gaps.sum() * 2 * math.pi)
    radius = draw(st.floats(500.0, 50_000.0))
    cx, cy = draw(st.floats(-1e4, 1e4)), draw(st.floats(-1e4, 1e4))
    verts = np.column_stack([cx + radius * np.cos(theta), cy + radius * np.sin(theta)])

    def combine(w: list[float]) -> tuple[Any, Any]:
        # A convex combination of the vertices: inside up to rounding (far below 1 mm).
        x, y = ((np.asarray(w) / sum(w)) @ verts).tolist()
        return (x, y)

    def inside() -> st.SearchStrategy[tuple[Any, Any]]:
        weights = st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n)
        return weights.filter(lambda w: sum(w) > 1e-3).map(combine)

    return verts.tolist(), inside


@st.composite
def valid_documents(draw: st.DrawFn) -> Doc:
    outline, points = draw(region())
    doc: Doc = {"name": draw(ids)}
    if outline is not None:
        doc["outline"] = outline
    refs = []
    for ident in draw(st.lists(ids, unique=True, min_size=MIN_REFERENCE_POINTS, max_size=5)):
        x, y = draw(points())
        if draw(st.booleans()):
            ref: Doc = {
                "id": ident,
                "kind": "plate",
                "x": x,
                "y": y,
                "facing_deg": draw(angle),
            }
            if draw(st.booleans()):
                ref["width_mm"] = draw(plate_width)
        else:
            ref = {"id": ident, "kind": "pole", "x": x, "y": y, "radius_mm": draw(pole_radius)}
        refs.append(ref)
    assume(_geometry_ok(refs))
    doc["reference_points"] = refs
    if draw(st.booleans()):
        nodes = []
        for ident in draw(st.lists(ids, unique=True, max_size=3)):
            node: Doc = {"id": ident}
            if draw(st.booleans()):
                node["heading_deg"] = draw(angle)
            if draw(st.booleans()):
                x, y = draw(points())
                node["initial"] = {"x": x, "y": y}
            nodes.append(node)
        doc["nodes"] = nodes
    if draw(st.booleans()):
        cals = []
        for ident in draw(st.lists(ids, unique=True, max_size=5)):
            x, y = draw(points())
            cals.append({"id": ident, "x": x, "y": y})
        doc["calibration_points"] = cals
    return doc


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_documents())
def test_valid_documents_parse_and_round_trip(doc: Doc) -> None:
    site = parse_site(copy.deepcopy(doc))
    assert isinstance(site, Site)
    assert [r.id for r in site.reference_points] == [r["id"] for r in doc["reference_points"]]
    for r, raw in zip(site.reference_points, doc["reference_points"], strict=True):
        assert (r.x, r.y) == (raw["x"], raw["y"])
    written = site_to_document(site)
    assert parse_site(written) == site
    assert loads_site(json.dumps(written), "json") == site
    assert loads_site(yaml.safe_dump(written), "yaml") == site
    _validator().validate(doc)


def _objects(doc: Doc) -> list[tuple[str, dict[str, Any]]]:
    """(path, object) of every object in a document: where an unknown key could go."""
    out: list[tuple[str, dict[str, Any]]] = [("", doc)]
    for section in ("reference_points", "nodes", "calibration_points"):
        for i, item in enumerate(doc.get(section, [])):
            out.append((f"{section}[{i}]", item))
            if "initial" in item:
                out.append((f"{section}[{i}].initial", item["initial"]))
    return out


def _setter(container: Any, key: Any) -> Callable[[Any], None]:
    def put(value: Any) -> None:
        container[key] = value

    return put


def _numbers(doc: Doc) -> list[tuple[str, Callable[[Any], None]]]:
    """(path, setter) of every numeric leaf of a document."""
    out: list[tuple[str, Callable[[Any], None]]] = []
    for i, vertex in enumerate(doc.get("outline", [])):
        for k in range(2):
            out.append((f"outline[{i}][{k}]", _setter(vertex, k)))
    for path, obj in _objects(doc):
        for key, value in obj.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                out.append((f"{path}.{key}" if path else key, _setter(obj, key)))
    return out


def _key_path(parent: str, key: str) -> str:
    """The documented path of a key: ``parent.key``, or ``parent["key"]`` for odd keys."""
    if re.fullmatch(r"[A-Za-z_$][A-Za-z0-9_$]*", key):
        return f"{parent}.{key}" if parent else key
    return f"{parent}[{json.dumps(key)}]"


KNOWN_FIELDS = {
    "$schema", "name", "outline", "reference_points", "nodes", "calibration_points", "id",
    "kind", "x", "y", "facing_deg", "width_mm", "radius_mm", "heading_deg", "initial",
}  # fmt: skip


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_documents(), st.data())
def test_single_mutations_are_rejected_naming_the_field(doc: Doc, data: st.DataObject) -> None:
    mutation = data.draw(st.sampled_from(["unknown key", "non-finite", "bool", "duplicate id"]))
    if mutation == "unknown key":
        path, obj = data.draw(st.sampled_from(_objects(doc)))
        key = data.draw(st.text(min_size=1, max_size=8).filter(lambda k: k not in KNOWN_FIELDS))
        obj[key] = data.draw(st.none() | st.integers() | st.text(max_size=3))
        expected = (_key_path(path, key), "unknown field")
        schema_rejects = True
    elif mutation in ("non-finite", "bool"):
        slots = _numbers(doc)
        assume(slots)
        path, setter = data.draw(st.sampled_from(slots))
        if mutation == "bool":
            setter(data.draw(st.booleans()))
            expected = (path, "expected a number, got boolean")
            schema_rejects = True
        else:
            setter(data.draw(st.sampled_from([math.nan, math.inf, -math.inf])))
            expected = (path, "must be a finite number")
            schema_rejects = False  # JSON text has no NaN; Python's validator lets it through
    else:
        sections = [
            s
            for s in ("reference_points", "nodes", "calibration_points")
            if len(doc.get(s, [])) >= 2
        ]
        assume(sections)
        section = data.draw(st.sampled_from(sections))
        items = doc[section]
        j = data.draw(st.integers(1, len(items) - 1))
        i = data.draw(st.integers(0, j - 1))
        items[j]["id"] = items[i]["id"]
        expected = (f"{section}[{j}].id", f"duplicate id {items[i]['id']!r}")
        schema_rejects = False
    lines = problems_of(doc)
    path, fragment = expected
    assert any(line.startswith(f"{path}: ") and fragment in line for line in lines), lines
    if schema_rejects:
        assert not _validator().is_valid(doc)


json_leaves = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5)
json_values = st.recursive(
    json_leaves,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=5), children, max_size=4)
    ),
    max_leaves=20,
)
field_names = st.sampled_from(sorted(KNOWN_FIELDS)) | st.text(max_size=4)
site_like = st.recursive(
    json_leaves,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(field_names, children, max_size=6)
    ),
    max_leaves=30,
)


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    json_values
    | site_like
    | valid_documents().map(lambda d: d | {"reference_points": [{"kind": "pole"}, 1]})
)
def test_parse_never_raises_anything_but_site_error(data: Any) -> None:
    try:
        site = parse_site(data)
    except SiteError as exc:
        lines = str(exc).splitlines()
        assert lines and all(": " in line for line in lines)
    else:
        assert isinstance(site, Site)


@settings(deadline=None)
@given(st.text(max_size=60), st.sampled_from(["json", "yaml", None]))
def test_loads_never_raises_anything_but_site_error(text: str, fmt: Any) -> None:
    # Anything but a SiteError propagates and fails the test.
    with contextlib.suppress(SiteError):
        loads_site(text, fmt)


# --------------------------------------------------------------------------- limits


def _ellipse(n: int) -> list[list[float]]:
    # Around the paper room: semi-axes sqrt(2) x the half sides, grown so even the polygon's
    # edges (not only its vertices) clear the room's corners.
    grow = 1.0 / math.cos(math.pi / n)
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    cx, cy = 5970 / 2, 7647 / 2
    k = math.sqrt(2) * grow
    out: list[list[float]] = np.column_stack(
        [cx + k * cx * np.cos(t), cy + k * cy * np.sin(t)]
    ).tolist()
    return out


def test_an_outline_at_the_vertex_limit_is_valid() -> None:
    doc = paper_doc() | {"outline": _ellipse(MAX_OUTLINE_VERTICES)}
    assert len(parse_site(doc).outline or ()) == MAX_OUTLINE_VERTICES


@pytest.mark.parametrize(
    ("section", "most", "item"),
    [
        ("outline", MAX_OUTLINE_VERTICES, [0, 0]),
        ("reference_points", MAX_REFERENCE_POINTS, {"id": "A"}),
        ("nodes", MAX_NODES, {"id": "n"}),
        ("calibration_points", MAX_CALIBRATION_POINTS, {"id": "c"}),
    ],
)
def test_a_list_over_its_limit_is_the_only_problem(section: str, most: int, item: Any) -> None:
    # Before: a 20 000-vertex outline was validated pairwise until the process was killed.
    doc = paper_doc() | {section: [item] * (most + 1)}
    assert problems_of(doc) == [
        f"{section}: at most {most} items (documented limit), got {most + 1}"
    ]


def test_far_coordinates_are_refused_before_any_geometry() -> None:
    # Before: an outline at 1e12 mm tried to allocate 149 GiB.
    doc = paper_doc()
    doc["outline"] = [[0, 0], [1e12, 0], [1e12, 1e12], [0, 1e12]]
    lines = problems_of(doc)
    assert lines[0] == (
        "outline[1][0]: must be within [-1e+06, 1e+06] mm (documented limit), got 1000000000000.0"
    )
    assert all(line.startswith("outline[") for line in lines)


@pytest.mark.parametrize(
    ("mutate", "path", "fragment"),
    [
        (_set(("reference_points", 0, "width_mm"), 1e-9), "reference_points[0].width_mm",
         "must be within [20, 5000] mm (documented limit), got 1e-09"),
        (_set(("reference_points", 0, "width_mm"), 6000), "reference_points[0].width_mm",
         "must be within [20, 5000] mm"),
        (_set(("reference_points", 2, "radius_mm"), 1e-9), "reference_points[2].radius_mm",
         "must be within [5, 2000] mm"),
        (_set(("reference_points", 1, "facing_deg"), 1e9), "reference_points[1].facing_deg",
         "must be within [-3600, 3600] deg"),
        (_set(("nodes", 0, "heading_deg"), -4000), "nodes[0].heading_deg",
         "must be within [-3600, 3600] deg"),
        (_set(("calibration_points", 0, "x"), -2e6), "calibration_points[0].x",
         "must be within [-1e+06, 1e+06] mm"),
        (_set(("nodes", 0, "initial"), {"x": 0, "y": 3e6}), "nodes[0].initial.y",
         "must be within [-1e+06, 1e+06] mm"),
        (_set(("reference_points", 0, "id"), "A" * 65), "reference_points[0].id",
         "at most 64 characters, got 65"),
        (_set(("name",), "r" * 129), "name", "at most 128 characters, got 129"),
        (_set(("$schema",), "s" * 2049), "$schema", "at most 2048 characters"),
        (_set(("reference_points",), []), "reference_points",
         "needs at least 3 reference points (to position and to calibrate), got 0"),
        (lambda d: d["reference_points"].pop(), "reference_points",
         "needs at least 3 reference points (to position and to calibrate), got 2"),
    ],
)  # fmt: skip
def test_limits_and_minimums_name_the_field(mutate: Mutation, path: str, fragment: str) -> None:
    doc = paper_doc()
    mutate(doc)
    assert_problem(doc, path, fragment)


def test_coincident_references_are_refused() -> None:
    doc = paper_doc()
    doc["reference_points"][2] = {"id": "P", "kind": "pole", "x": 0, "y": 1410, "radius_mm": 5}
    assert_problem(doc, "reference_points[2]", "coincides with reference_points[0] (4.0 mm apart")


def test_overlapping_poles_are_refused() -> None:
    doc = paper_doc()
    doc["reference_points"].append(
        {"id": "Q", "kind": "pole", "x": 5050, "y": 5000, "radius_mm": 40.5}
    )
    assert_problem(doc, "reference_points[3]", "pole overlaps the pole reference_points[2]")


def test_collinear_references_are_refused() -> None:
    doc = paper_doc()
    for k, ref in enumerate(doc["reference_points"]):
        ref.update(x=1000 * (k + 1), y=7647)
        if ref["kind"] == "plate":
            ref["facing_deg"] = 270
    assert_problem(doc, "reference_points", "all lie within 0.0 mm of one straight line")
    doc["reference_points"][2]["y"] = 7647 - 99
    assert_problem(doc, "reference_points", "all lie within 49.4 mm of one straight line")
    doc["reference_points"][2]["y"] = 7647 - 250
    parse_site(doc)


def test_many_problems_are_capped() -> None:
    doc = paper_doc()
    doc["outline"] = [[True, True]] * 40
    lines = problems_of(doc)
    assert len(lines) == MAX_PROBLEMS + 1
    assert lines[-1] == f"document: ... and {80 - MAX_PROBLEMS} more problems"


def test_documents_over_the_size_limit_are_refused_unread(tmp_path: Path) -> None:
    big = b"{" + b" " * MAX_SITE_DOCUMENT_BYTES + b"}"
    with pytest.raises(SiteError, match=r"too large .* at most 1048576 bytes"):
        parse_site_bytes(big)
    with pytest.raises(SiteError, match="too large"):
        loads_site(big.decode())
    path = tmp_path / "big.json"
    path.write_bytes(big)
    with pytest.raises(SiteError, match=r"big\.json: too large"):
        load_site(path)


def test_parse_site_bytes_reads_what_load_site_reads() -> None:
    assert parse_site_bytes(EXAMPLE_JSON.read_bytes()) == load_site(EXAMPLE_JSON)
    assert parse_site_bytes(b"\xef\xbb\xbf" + EXAMPLE_YAML.read_bytes()) == load_site(EXAMPLE_YAML)
    with pytest.raises(SiteError, match="<bytes>: not UTF-8 text"):
        parse_site_bytes(b"\x89PNG\r\n\x1a\n\xff")


@pytest.mark.parametrize(
    "text",
    [
        # a "billion laughs": 9 levels of 9 aliases
        "a: &a [1,1,1,1,1,1,1,1,1]\n"
        + "".join(
            f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n"
            for p, c in zip("abcdefgh", "bcdefghi", strict=True)
        )
        + "name: *i\n",
        "name: r\nreference_points: [{x: " + "9" * 5000 + "}]\n",
    ],
)
def test_hostile_yaml_is_refused_cheaply(text: str) -> None:
    with pytest.raises(SiteError, match="invalid YAML"):
        loads_site(text, "yaml")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200) | valid_documents().map(lambda d: json.dumps(d).encode()))
def test_any_bytes_give_a_site_or_a_site_error(data: bytes) -> None:
    try:
        site = parse_site_bytes(data)
    except SiteError as exc:
        assert str(exc)
    else:
        assert isinstance(site, Site)
        assert len(site.reference_points) <= MAX_REFERENCE_POINTS


def test_the_limits_table_in_the_docs_matches_the_code() -> None:
    text = (ROOT / "docs" / "site-document.md").read_text()
    rows = dict(re.findall(r"^\| `([A-Z_]+)` \| ([0-9,.]+) ", text, flags=re.MULTILINE))
    for name in (
        "MAX_SITE_DOCUMENT_BYTES", "MAX_OUTLINE_VERTICES", "MAX_REFERENCE_POINTS",
        "MIN_REFERENCE_POINTS", "MAX_NODES", "MAX_CALIBRATION_POINTS", "MAX_COORDINATE_MM",
        "MAX_ANGLE_DEG", "MIN_PLATE_WIDTH_MM", "MAX_PLATE_WIDTH_MM", "MIN_POLE_RADIUS_MM",
        "MAX_POLE_RADIUS_MM", "MIN_REFERENCE_SEPARATION_MM", "MIN_REFERENCE_SPREAD_MM",
        "MAX_ID_LENGTH", "MAX_NAME_LENGTH", "MAX_SCHEMA_URI_LENGTH",
    ):  # fmt: skip
        assert name in rows, name
        assert float(rows[name].replace(",", "")) == getattr(limits, name), name
