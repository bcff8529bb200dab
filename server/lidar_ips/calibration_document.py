"""The calibration document: bytes or a file <-> :class:`lidar_ips.core.calibration.Calibration`.

The format is described in ``docs/calibration-document.md``; the field rules live in
:meth:`Calibration.from_document` (pure, in the core) and the limits in
:mod:`lidar_ips.core.limits`. This module is the boundary for documents from outside (a file
for ``lidar-ips locate``, a REST body for the gateway, the fuzz script): any bytes give a
:class:`Calibration` or a :class:`CalibrationError` naming the file and the field, never
another exception, at a cost bounded by :data:`limits.MAX_CALIBRATION_DOCUMENT_BYTES`.

Applying a calibration to a site goes through :func:`calibration_for_site`, which refuses a
calibration made for another site (name, reference ids or kinds) and warns when the survey
changed since.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lidar_ips.core import limits
from lidar_ips.core.calibration import Calibration
from lidar_ips.core.site import Site
from lidar_ips.errors import CalibrationError


def _json_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` that rejects duplicate keys (json keeps the last silently)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r} in an object")
        out[key] = value
    return out


def parse_calibration_bytes(data: bytes, *, source: str = "<bytes>") -> Calibration:
    """A calibration document's bytes (UTF-8 JSON, BOM allowed) -> :class:`Calibration`.

    Raises :class:`CalibrationError` (``source: what``) for anything else: too large, not
    UTF-8, not JSON, or a field that is wrong (named by its JSON path)."""
    if len(data) > limits.MAX_CALIBRATION_DOCUMENT_BYTES:
        raise CalibrationError(
            f"{source}: too large ({len(data)} bytes): a calibration document is at most "
            f"{limits.MAX_CALIBRATION_DOCUMENT_BYTES} bytes (documented limit)"
        )
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CalibrationError(
            f"{source}: not a calibration document: not UTF-8 text (byte {exc.start})"
        ) from exc
    try:
        doc = json.loads(text, object_pairs_hook=_json_object)
    except json.JSONDecodeError as exc:
        raise CalibrationError(
            f"{source}: line {exc.lineno}, column {exc.colno}: invalid JSON: {exc.msg}"
        ) from exc
    except (ValueError, RecursionError) as exc:
        raise CalibrationError(f"{source}: invalid JSON: {exc}") from exc
    try:
        return Calibration.from_document(doc)
    except CalibrationError as exc:
        raise CalibrationError(f"{source}: {exc}") from exc


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration document file (see :func:`parse_calibration_bytes`)."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            # One byte beyond the limit tells a file over it without reading all of it.
            data = f.read(limits.MAX_CALIBRATION_DOCUMENT_BYTES + 1)
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    return parse_calibration_bytes(data, source=str(p))


def calibration_for_site(calibration: Calibration, site: Site) -> tuple[Calibration, list[str]]:
    """``calibration`` matched to ``site`` by reference id, and warnings to show
    (:meth:`Calibration.for_site`); raises :class:`CalibrationMismatchError` when it was
    made for another site, other reference ids or kinds."""
    return calibration.for_site(site)
