"""The calibration document is read from files: bad input must give a clear error."""

from __future__ import annotations

import contextlib
import json
import math
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.calibration_document import load_calibration, parse_calibration_bytes
from lidar_ips.core import limits
from lidar_ips.core.calibration import Calibration, ResidualField, Survey
from lidar_ips.core.site import Site
from lidar_ips.errors import CalibrationError, CalibrationMismatchError, LidarIpsError
from lidar_ips.sim.scenes import build_scene

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4)
    ),
    max_leaves=20,
)


def _valid_document() -> dict[str, Any]:
    site = build_scene("paper-room", seed=0).site
    doc = Calibration.uncalibrated(site).to_document()
    out: dict[str, Any] = json.loads(json.dumps(doc))
    return out


def test_round_trip_of_the_identity_calibration() -> None:
    doc = _valid_document()
    again = Calibration.from_document(doc).to_document()
    assert json.loads(json.dumps(again)) == doc


@settings(max_examples=300, deadline=None)
@given(json_values)
def test_arbitrary_json_is_refused_with_our_error(value: Any) -> None:
    # Only our error may escape (anything else fails the test).
    with contextlib.suppress(LidarIpsError):
        Calibration.from_document(value)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_a_damaged_valid_document_is_refused_or_read(data: st.DataObject) -> None:
    doc = _valid_document()
    key = data.draw(st.sampled_from(sorted(doc)))
    doc[key] = data.draw(json_values)
    with contextlib.suppress(LidarIpsError):
        Calibration.from_document(doc)


def test_missing_field_is_named() -> None:
    doc = _valid_document()
    del doc["references"]
    with pytest.raises(LidarIpsError, match="references"):
        Calibration.from_document(doc)


# --------------------------------------------------------------------------- fields


def _joint_like() -> Calibration:
    """A calibration with everything per reference (biases, covariance, residual field)."""
    site = build_scene("paper-room", seed=0).site
    base = Calibration.uncalibrated(site)
    n = base.n_refs
    rng = np.random.default_rng(4)
    a = rng.normal(size=(3 * n + 1, 3 * n + 1))
    refs = tuple(
        replace(r, bias_mm=10.0 * (k + 1), xy=(r.xy[0] + k, r.xy[1] - k))
        for k, r in enumerate(base.references)
    )
    field = ResidualField.build(
        rng.uniform(0, 5000, size=(4, 2)),
        rng.normal(0, 3, size=(4, n)),
        np.full((4, n), 1.0),
        amplitude_mm=4.0,
    )
    return replace(
        base,
        method="joint",
        references=refs,
        scale=1e-3,
        covariance=a @ a.T + np.eye(3 * n + 1),
        residual_field=field,
    )


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("scale", -1, "scale: must be within [-0.5, 0.5], got -1"),
        ("scale", 0.75, "scale: must be within [-0.5, 0.5], got 0.75"),
        ("scale", True, "scale: expected a number, got boolean"),
        ("scale", "0", "scale: expected a number, got string"),
        ("scale", math.nan, "scale: must be a finite number, got nan"),
        ("scale", None, "scale: expected a number, got null"),
        ("scale_sigma", -1.0, "scale_sigma: must be within [0, 1], got -1"),
        ("method", "magic", "method: must be paper, joint or none"),
        ("site_name", 5, "site_name: expected a string, got number"),
        ("references", [], "references: must not be empty"),
        ("references", {}, "references: expected an array, got object"),
        ("covariance", [[1.0]], "covariance: expected 10 rows, got 1"),
        ("extra", 1, "extra: unknown field"),
        ("schema_version", 3, "schema_version: 3 is not supported"),
        ("schema_version", True, "schema_version: True is not supported"),
        ("kind", "site", "kind: not a calibration document"),
        ("survey", None, "survey: expected an object, got null"),
    ],
)
def test_a_wrong_field_is_named(key: str, value: Any, message: str) -> None:
    doc = _valid_document()
    doc[key] = value
    with pytest.raises(CalibrationError) as info:
        Calibration.from_document(doc)
    assert str(info.value).startswith(message), str(info.value)


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("references", 1, "xy", 0), None, "references[1].xy[0]: expected a number, got null"),
        (("references", 1, "xy", 0), 1e9, "references[1].xy[0]: must be within"),
        (("references", 0, "bias_mm"), math.inf, "references[0].bias_mm: must be a finite"),
        (("references", 0, "samples_used"), -3, "references[0].samples_used: expected an int"),
        (("references", 0, "id"), None, "references[0].id: expected a string, got null"),
        (("references", 2, "id"), "A", "references[2].id: duplicate id 'A'"),
        (("survey", "fingerprint"), "sha256:0", "survey.fingerprint: does not match"),
        (("survey", "references", 0, "kind"), "disc", "survey.references[0].kind: must be"),
    ],
)
def test_a_wrong_nested_field_is_named(path: tuple[Any, ...], value: Any, message: str) -> None:
    doc = _valid_document()
    node: Any = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(CalibrationError) as info:
        Calibration.from_document(doc)
    assert str(info.value).startswith(message), str(info.value)


def test_a_full_calibration_round_trips() -> None:
    cal = _joint_like()
    doc = json.loads(json.dumps(cal.to_document(), allow_nan=False))
    back = Calibration.from_document(doc)
    assert back.to_document() == doc
    xy = np.array([2000.0, 3000.0])
    r = np.array([3000.0, 4000.0, 5000.0])
    np.testing.assert_array_equal(back.correct_ranges(r, xy), cal.correct_ranges(r, xy))
    doc["residual_field"]["alpha"] = doc["residual_field"]["alpha"][:2]
    with pytest.raises(CalibrationError, match=r"residual_field\.alpha: expected 4 rows, got 2"):
        Calibration.from_document(doc)


def test_limits_are_checked_before_anything_is_built() -> None:
    doc = _valid_document()
    doc["warnings"] = ["x" * (limits.MAX_CALIBRATION_STRING_LENGTH + 1)]
    with pytest.raises(CalibrationError, match=r"warnings\[0\]: a string of 4097 characters"):
        Calibration.from_document(doc)
    doc = _valid_document()
    doc["walks"] = [{}] * (limits.MAX_CALIBRATION_ITEMS + 1)
    with pytest.raises(CalibrationError, match=r"walks: 10001 items \(at most 10000"):
        Calibration.from_document(doc)
    deep: Any = 0
    for _ in range(limits.MAX_CALIBRATION_DEPTH + 2):
        deep = [deep]
    with pytest.raises(CalibrationError, match="nested deeper than 8"):
        Calibration.from_document(_valid_document() | {"points": deep})


# --------------------------------------------------------------------------- bytes and files


def test_a_binary_file_is_a_clear_error(tmp_path: Path) -> None:
    # Before: UnicodeDecodeError.
    path = tmp_path / "cal.json"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    with pytest.raises(CalibrationError, match=r"cal\.json: not a calibration document: not UTF-8"):
        load_calibration(path)


def test_files_and_bytes(tmp_path: Path) -> None:
    text = json.dumps(_valid_document())
    path = tmp_path / "cal.json"
    path.write_text(text)
    assert load_calibration(path).to_document() == _valid_document()
    assert parse_calibration_bytes(b"\xef\xbb\xbf" + text.encode()).site_name == "paper-room"
    with pytest.raises(CalibrationError, match=r"absent\.json: cannot read"):
        load_calibration(tmp_path / "absent.json")
    with pytest.raises(CalibrationError, match=r"<bytes>: line 1, column 2: invalid JSON"):
        parse_calibration_bytes(b"{x")
    with pytest.raises(CalibrationError, match="duplicate key 'scale'"):
        parse_calibration_bytes(b'{"scale": 0, "scale": 1}')
    with pytest.raises(CalibrationError, match="invalid JSON"):
        parse_calibration_bytes(b"[" * 100_000)
    big = b" " * (limits.MAX_CALIBRATION_DOCUMENT_BYTES + 1)
    with pytest.raises(CalibrationError, match="too large"):
        parse_calibration_bytes(big)
    with pytest.raises(CalibrationError, match=r"<bytes>: scale: must be within"):
        parse_calibration_bytes(json.dumps(_valid_document() | {"scale": 0.9}).encode())


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300) | st.builds(lambda v: json.dumps(v).encode(), json_values))
def test_any_bytes_give_a_calibration_or_a_calibration_error(data: bytes) -> None:
    with contextlib.suppress(CalibrationError):
        assert isinstance(parse_calibration_bytes(data), Calibration)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_a_damaged_leaf_is_refused_with_our_error_or_read_in_range(data: st.DataObject) -> None:
    doc = _valid_document()
    ref = data.draw(st.integers(0, len(doc["references"]) - 1))
    key = data.draw(st.sampled_from(sorted(doc["references"][ref])))
    doc["references"][ref][key] = data.draw(json_values | st.floats())
    try:
        cal = Calibration.from_document(doc)
    except CalibrationError:
        return
    assert np.all(np.isfinite(cal.ref_xy())) and np.all(np.abs(cal.ref_xy()) <= 1e6)
    assert np.all(np.isfinite(cal.bias()))


# --------------------------------------------------------------------------- fit to the site


def _site() -> Site:
    return build_scene("paper-room", seed=0).site


def test_another_sites_calibration_is_refused() -> None:
    cal = Calibration.uncalibrated(_site())
    with pytest.raises(CalibrationMismatchError, match="made for site 'paper-room', not 'other'"):
        cal.for_site(replace(_site(), name="other"))


def test_reference_ids_that_differ_are_refused_not_matched_by_order() -> None:
    site = _site()
    cal = Calibration.uncalibrated(site)
    renamed = replace(
        site,
        reference_points=(replace(site.reference_points[0], id="Z"), *site.reference_points[1:]),
    )
    with pytest.raises(
        CalibrationMismatchError, match=r"it has no reference 'Z'.*no reference 'A'"
    ):
        cal.for_site(renamed)


def test_the_same_ids_in_another_order_are_matched_by_id() -> None:
    site = _site()
    cal = replace(_joint_like(), survey=None)
    order = [2, 0, 1]
    shuffled = replace(site, reference_points=tuple(site.reference_points[k] for k in order))
    got, _ = cal.for_site(shuffled)
    assert [r.ref_id for r in got.references] == [site.reference_points[k].id for k in order]
    xy = np.array([[2500.0, 3500.0]])
    np.testing.assert_allclose(got.range_sigma_at(xy)[0], cal.range_sigma_at(xy)[0][order])
    r = np.array([3000.0, 4000.0, 5000.0])
    np.testing.assert_allclose(
        got.correct_ranges(r[order], xy[0]), cal.correct_ranges(r, xy[0])[order]
    )


def test_a_pole_calibration_applied_to_plates_is_refused() -> None:
    site = _site()
    poles = replace(
        site,
        reference_points=tuple(
            replace(r, kind="pole", radius_mm=40.0, facing_deg=None, width_mm=None)
            for r in site.reference_points
        ),
    )
    with pytest.raises(CalibrationMismatchError, match=r"reference 'A' is a plate .* as a pole"):
        Calibration.uncalibrated(poles).for_site(site)


def test_a_reference_moved_since_is_a_warning_naming_it() -> None:
    site = _site()
    cal = Calibration.uncalibrated(site)
    c = site.reference("C")
    moved = replace(
        site,
        reference_points=tuple(
            replace(r, x=r.x - 75.0, y=r.y + 100.0) if r.id == "C" else r
            for r in site.reference_points
        ),
    )
    same, none = cal.for_site(site)
    assert none == [] and same is cal
    _, warnings = cal.for_site(moved)
    assert len(warnings) == 1
    assert warnings[0].startswith(
        f"reference C moved 125.0 mm since the calibration (surveyed at ({c.x:g}"
    )


def test_an_older_document_is_read_with_a_warning_it_cannot_be_checked() -> None:
    doc = _valid_document()
    del doc["survey"]
    doc["schema_version"] = 1
    cal = Calibration.from_document(doc)
    assert cal.survey is None
    _, warnings = cal.for_site(_site())
    assert warnings == [
        "the calibration document (schema_version 1) records no survey: reference kinds and "
        "sizes cannot be checked against the site (recalibrate to record them)"
    ]


def test_the_fingerprint_ignores_order_and_sees_sizes() -> None:
    site = _site()
    a = Survey.of(site)
    b = Survey.of(replace(site, reference_points=site.reference_points[::-1]))
    assert a.fingerprint == b.fingerprint and a.fingerprint.startswith("sha256:")
    wider = replace(
        site,
        reference_points=(
            replace(site.reference_points[0], width_mm=300.0),
            *site.reference_points[1:],
        ),
    )
    assert Survey.of(wider).fingerprint != a.fingerprint
    _, warnings = Calibration.uncalibrated(site).for_site(wider)
    assert warnings == ["reference A: its width changed since the calibration (160 -> 300 mm)"]


def test_the_limits_table_in_the_docs_matches_the_code() -> None:
    doc = Path(__file__).resolve().parents[2] / "docs" / "calibration-document.md"
    rows = dict(re.findall(r"^\| `([A-Z_]+)` \| ([0-9,.]+) ", doc.read_text(), flags=re.M))
    assert len(rows) == 8
    for name, value in rows.items():
        assert float(value.replace(",", "")) == getattr(limits, name), name
