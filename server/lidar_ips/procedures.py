"""Installer procedures over decoded captures: the data a calibration is computed from.

Shared by ``lidar-ips calibrate`` and the accuracy benchmark so both run the same path. A
capture is given as an iterable of decoded :class:`~lidar_ips.core.x2.PacketBatch` es; the
uncalibrated engine tracks the node through it and the raw observations it fused are kept.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from lidar_ips.core.calibration import PointCapture, WalkCapture, WalkEpoch
from lidar_ips.core.engine import EngineConfig, PoseRecord, PositioningEngine
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import PacketBatch
from lidar_ips.errors import CalibrationError

Progress = Callable[[int], object]


def track_capture(
    site: Site,
    batches: Iterable[PacketBatch],
    *,
    node_id: str | None,
    initial_xy: tuple[float, float] | None,
    heading_deg: float | None,
    progress: Progress | None = None,
) -> list[PoseRecord]:
    """Poses of the uncalibrated engine (no EC, no RPUM) over one capture."""
    engine = PositioningEngine(
        site,
        node_id,
        None,
        EngineConfig(use_ec=False, use_rpum=False),
        initial_xy=initial_xy,
        heading_deg=heading_deg,
    )
    records: list[PoseRecord] = []
    for batch in batches:
        got = engine.feed(batch)
        records += got
        if progress is not None:
            progress(len(got))
    records += engine.finish()
    return records


def point_capture(
    site: Site,
    point_id: str,
    captures: Iterable[tuple[str, Iterable[PacketBatch]]],
    *,
    node_id: str | None,
    heading_deg: float | None,
    progress: Progress | None = None,
) -> PointCapture:
    """Observations while standing on calibration point ``point_id`` (one or more captures,
    each ``(source name, batches)``)."""
    try:
        cp = site.calibration_point(point_id)
    except KeyError as exc:
        known = ", ".join(p.id for p in site.calibration_points) or "none"
        raise CalibrationError(
            f"point {point_id!r} is not a calibration point of site {site.name!r} (known: {known})"
        ) from exc
    obs = []
    sources = []
    for name, batches in captures:
        records = track_capture(
            site,
            batches,
            node_id=node_id,
            initial_xy=(cp.x, cp.y),
            heading_deg=heading_deg,
            progress=progress,
        )
        obs += [o for r in records for o in r.observations]
        sources.append(name)
    return PointCapture(point_id, cp.x, cp.y, tuple(obs), sources=tuple(sources))


def walk_capture(
    site: Site,
    name: str,
    batches: Iterable[PacketBatch],
    *,
    node_id: str | None,
    initial_xy: tuple[float, float] | None,
    heading_deg: float | None,
    progress: Progress | None = None,
) -> WalkCapture:
    """Revolutions of a walk with no ground truth, with the engine's poses as start values."""
    records = track_capture(
        site,
        batches,
        node_id=node_id,
        initial_xy=initial_xy,
        heading_deg=heading_deg,
        progress=progress,
    )
    epochs = tuple(
        WalkEpoch(r.observations, (r.x_mm, r.y_mm)) for r in records if r.has_fix and r.observations
    )
    return WalkCapture(epochs, source=name)
