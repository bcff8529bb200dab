"""The site model: reference points, outline, nodes and calibration points (room frame).

Room frame: millimetres, x to the right, y up, bearings in degrees counter-clockwise from
+x. A ``plate`` reference is a flat target whose ``(x, y)`` is the centre of its front face
and whose face looks towards ``facing_deg``; a ``pole`` is a cylinder with axis at ``(x, y)``
and radius ``radius_mm``. A node's ``heading_deg`` is the room bearing of its X2's 0 degree
mark (see ``lidar_ips.core.x2``).

This module is pure (numpy and the standard library). Parsing and validating the JSON/YAML
site document happens in the shell (``lidar_ips.site_document``), which builds these.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

ReferenceKind = Literal["plate", "pole"]

DEFAULT_PLATE_WIDTH_MM = 160.0
"""Plate width when the document gives none: the paper's plates (and 2-3 beams at 5 m)."""


@dataclass(frozen=True)
class ReferencePoint:
    id: str
    x: float
    y: float
    kind: ReferenceKind = "plate"
    facing_deg: float | None = None
    width_mm: float | None = None
    radius_mm: float | None = None

    @property
    def xy(self) -> npt.NDArray[np.float64]:
        return np.array([self.x, self.y], dtype=np.float64)

    @property
    def plate_width_mm(self) -> float:
        return self.width_mm if self.width_mm is not None else DEFAULT_PLATE_WIDTH_MM


@dataclass(frozen=True)
class InitialPose:
    x: float
    y: float


@dataclass(frozen=True)
class NodeConfig:
    id: str
    heading_deg: float | None = None
    initial: InitialPose | None = None


@dataclass(frozen=True)
class CalibrationPoint:
    id: str
    x: float
    y: float

    @property
    def xy(self) -> npt.NDArray[np.float64]:
        return np.array([self.x, self.y], dtype=np.float64)


@dataclass(frozen=True)
class Site:
    name: str
    reference_points: tuple[ReferencePoint, ...]
    outline: tuple[tuple[float, float], ...] | None = None
    nodes: tuple[NodeConfig, ...] = field(default_factory=tuple)
    calibration_points: tuple[CalibrationPoint, ...] = field(default_factory=tuple)

    def ref_xy(self) -> npt.NDArray[np.float64]:
        """(n_refs, 2) float64 surveyed reference coordinates, room frame, mm."""
        return np.array([[r.x, r.y] for r in self.reference_points], dtype=np.float64).reshape(
            -1, 2
        )

    def ref_index(self, ref_id: str) -> int:
        for i, r in enumerate(self.reference_points):
            if r.id == ref_id:
                return i
        raise KeyError(f"site {self.name!r} has no reference point {ref_id!r}")

    def reference(self, ref_id: str) -> ReferencePoint:
        return self.reference_points[self.ref_index(ref_id)]

    def node(self, node_id: str) -> NodeConfig:
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(f"site {self.name!r} has no node {node_id!r}")

    def calibration_point(self, point_id: str) -> CalibrationPoint:
        for p in self.calibration_points:
            if p.id == point_id:
                return p
        raise KeyError(f"site {self.name!r} has no calibration point {point_id!r}")

    def outline_array(self) -> npt.NDArray[np.float64] | None:
        """(n_vertices, 2) float64 outline polygon, or None."""
        if self.outline is None:
            return None
        return np.array(self.outline, dtype=np.float64)
