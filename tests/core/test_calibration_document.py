"""The calibration document is read from files: bad input must give a clear error."""

from __future__ import annotations

import contextlib
import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.calibration import Calibration
from lidar_ips.errors import LidarIpsError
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
