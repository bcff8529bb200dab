"""The documented limits of site and calibration documents, in one place.

Every document that comes from outside (a file today, a REST body in the gateway) is checked
against these *before* any allocation that grows with its content or any geometry, so the
cost of validating, and of positioning with, any accepted document is bounded. They are
published in ``docs/site-document.md`` and ``docs/calibration-document.md`` (a test checks
the tables there against these values) and, where JSON Schema can say it, in
``docs/site.schema.json``.

Why each value: a surveyed room has a few to a few tens of outline vertices and references;
the limits leave an order of magnitude beyond any real installation while keeping the worst
accepted document cheap (validation in milliseconds, a localisation's likelihood field and
the engine's per-revolution work bounded, see ``benchmarks/site_scale.py``).
"""

from __future__ import annotations

from typing import Final

# --------------------------------------------------------------------------- site documents

MAX_SITE_DOCUMENT_BYTES: Final = 1_048_576
"""Size of a site document's text (1 MiB; the paper's room is 1 KB)."""
MAX_OUTLINE_VERTICES: Final = 1000
"""Outline polygon vertices (a traced floor plan has tens)."""
MAX_REFERENCE_POINTS: Final = 128
"""Reference points of one site (their calibration's covariance is (3n+1)^2 numbers)."""
MIN_REFERENCE_POINTS: Final = 3
"""Reference points needed to position and to calibrate: a track starts only from a verified
one-revolution fix of at least 3 references (``engine``), and the joint calibration needs 3
(``calibration.fit_joint``); with 2 the engine would run and never fix."""
MAX_NODES: Final = 256
MAX_CALIBRATION_POINTS: Final = 256
MAX_COORDINATE_MM: Final = 1_000_000.0
"""|x| and |y| of every point, mm (1 km; orientation tests stay exact far beyond)."""
MAX_ANGLE_DEG: Final = 3600.0
"""|facing_deg| and |heading_deg|, degrees (kept as given, so ten turns either way)."""
MIN_PLATE_WIDTH_MM: Final = 20.0
"""A plate narrower than this returns no beam at range: the X2's beams are ~0.7 deg apart
(61 mm at 5 m), and a face must hold one to be measured at all."""
MAX_PLATE_WIDTH_MM: Final = 5000.0
MIN_POLE_RADIUS_MM: Final = 5.0
"""A pole thinner than 10 mm across is below the X2's spot size at range."""
MAX_POLE_RADIUS_MM: Final = 2000.0
MIN_REFERENCE_SEPARATION_MM: Final = 20.0
"""Two references whose positions are closer than this are the same point surveyed twice
(their ranges cannot be told apart); two poles may also not overlap."""
MIN_REFERENCE_SPREAD_MM: Final = 100.0
"""The references must not all lie within this distance of one straight line: collinear
references leave the side of the line undetermined (a mirror pose fits every range)."""
MAX_ID_LENGTH: Final = 64
"""Characters of an id (reference, node, calibration point)."""
MAX_NAME_LENGTH: Final = 128
"""Characters of the site's name."""
MAX_SCHEMA_URI_LENGTH: Final = 2048
MAX_PROBLEMS: Final = 50
"""Problems listed in one error message before the rest are counted in one line."""

# --------------------------------------------------------------------------- calibration documents

MAX_CALIBRATION_DOCUMENT_BYTES: Final = 16_777_216
"""Size of a calibration document (16 MiB: 128 references' covariance is ~3.5 MB of text)."""
MAX_CALIBRATION_ITEMS: Final = 10_000
"""Entries of any list in a calibration document other than the covariance (points, walks,
warnings, cost history, residual-field centres)."""
MAX_CALIBRATION_STRING_LENGTH: Final = 4096
"""Characters of any string in a calibration document (warnings, capture file names)."""
MAX_CALIBRATION_DEPTH: Final = 8
"""Nesting of arrays and objects in a calibration document (it needs 5)."""
MAX_ABS_SCALE: Final = 0.5
"""|scale|: the range scale error ``s`` (ranges read (1 + s) d + b); real units are within
0.01, and 1 + s must stay well away from 0 (the engine divides by it)."""
MAX_ABS_BIAS_MM: Final = 10_000.0
"""|bias_mm|, |offsets| and residual-field values, mm."""
MAX_LENGTH_SCALE_MM: Final = 1_000_000.0
"""The residual field's length scale, mm (> 0)."""
