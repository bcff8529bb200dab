"""What the REST routes do, one function per operation: validate against the domain, call the
repository, map rows to the public models of :mod:`lidar_ips.api.schemas`.

The routers only parse the request, call one function here and commit. Errors are the
exception tree's (:mod:`lidar_ips.errors`), mapped to statuses by :mod:`lidar_ips.api.errors`:
a document or value we reject is 422 (``SiteError``, ``CalibrationError``, ``UsageError``),
a request that contradicts the current state 409 (``ConflictError``).
"""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import AsyncIterator, Iterable, Mapping, Sequence
from dataclasses import replace
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from lidar_ips.api import schemas as s
from lidar_ips.api.gateway import Gateway
from lidar_ips.calibration_document import calibration_for_site, parse_calibration_bytes
from lidar_ips.core import limits
from lidar_ips.core.calibration import Calibration, PointCapture, calibrate
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.site import CalibrationPoint, ReferencePoint, Site
from lidar_ips.errors import (
    CalibrationError,
    CalibrationMismatchError,
    ConflictError,
    NotFoundError,
    SiteError,
    UsageError,
)
from lidar_ips.procedures import check_capture_position, consensus
from lidar_ips.site_document import parse_site_bytes, site_document_problems, site_to_document
from lidar_ips.storage import repository as repo
from lidar_ips.storage.database import reading
from lidar_ips.storage.models import (
    NAME_LENGTH,
    ApiKeyRow,
    CalibrationDocumentRow,
    CalibrationRunRow,
    NodeRow,
    PoseRow,
    ReferenceRevision,
    SiteRow,
)

# --------------------------------------------------------------------------- API keys


def key_public(row: ApiKeyRow) -> s.ApiKeyPublic:
    return s.ApiKeyPublic(
        id=row.prefix,
        name=row.name,
        role=_role(row.role),
        created_by=row.created_by,
        created_at=row.created_at,
        last_used_at=row.last_used_at,
        revoked_at=row.revoked_at,
    )


def _role(name: str) -> s.RoleName:
    if name == "admin":
        return "admin"
    return "operator" if name == "operator" else "viewer"


# --------------------------------------------------------------------------- sites


async def site_public(db: AsyncSession, row: SiteRow) -> s.SitePublic:
    refs = await repo.current_references(db, row.id)
    nodes = await repo.list_nodes(db, row.id)
    cal = await repo.calibration_in_force(db, row.id)
    return s.SitePublic(
        name=row.name,
        outline=row.outline,
        calibration_points=[
            s.CalibrationPointPublic(id=p["id"], x_mm=p["x"], y_mm=p["y"])
            for p in row.calibration_points
        ],
        references=len(refs),
        nodes=[n.name for n in nodes],
        calibration_in_force=None if cal is None else cal.id,
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


def _check_addressable(site: Site) -> None:
    """Refuse ids the API could not address: longer than the database column, or with a
    ``/`` (ids are URL path segments)."""
    problems = []
    if len(site.name) > NAME_LENGTH:
        problems.append(f"name: at most {NAME_LENGTH} characters on the gateway")
    if "/" in site.name:
        problems.append("name: must not contain '/' on the gateway (it is a URL segment)")
    for section, ids in (
        ("reference_points", [r.id for r in site.reference_points]),
        ("nodes", [n.id for n in site.nodes]),
        ("calibration_points", [p.id for p in site.calibration_points]),
    ):
        for i, ident in enumerate(ids):
            if "/" in ident:
                problems.append(f"{section}[{i}].id: must not contain '/' on the gateway")
    if problems:
        raise SiteError("\n".join(problems))


def parse_site_body(body: bytes, content_type: str | None) -> Site:
    """A site document from a request body: JSON, or YAML when the content type says so;
    every limit and check of :mod:`lidar_ips.site_document` applies (SiteError: 422)."""
    fmt: Literal["json", "yaml"] = "yaml" if content_type and "yaml" in content_type else "json"
    site = parse_site_bytes(body, fmt, source="body")
    _check_addressable(site)
    return site


async def _last_revision_id(db: AsyncSession, site_id: int) -> int:
    history = await repo.reference_history(db, site_id)
    return max((r.id for r in history), default=0)


async def import_site(
    db: AsyncSession, site: Site, *, author: str, create_only: bool = False
) -> tuple[s.SiteImported, list[ReferenceRevision]]:
    """Create or update a site from its document; the revisions made (to publish)."""
    try:
        existing: SiteRow | None = await repo.get_site(db, site.name)
    except NotFoundError:
        existing = None
    if existing is not None and create_only:
        raise ConflictError(f"site {site.name!r} exists already (PUT /sites/{{site}} updates it)")
    before = 0 if existing is None else await _last_revision_id(db, existing.id)
    row, made = await repo.import_site(db, site, author=author)
    new = [r for r in await repo.reference_history(db, row.id) if r.id > before]
    public = await site_public(db, row)
    return s.SiteImported(site=public, created=existing is None, revisions=made), new


async def export_site(db: AsyncSession, name: str) -> dict[str, Any]:
    return site_to_document(await repo.load_site(db, name))


def revision_message(site: str, rev: ReferenceRevision) -> dict[str, Any]:
    """The ``reference_revision`` push message of one revision."""
    return {
        "type": "reference_revision",
        "site": site,
        "ref_id": rev.ref_id,
        "revision": rev.revision,
        "deleted": rev.deleted,
        "kind": rev.kind,
        "x_mm": rev.x_mm,
        "y_mm": rev.y_mm,
        "facing_deg": rev.facing_deg,
        "width_mm": rev.width_mm,
        "radius_mm": rev.radius_mm,
        "source": rev.source,
        "author": rev.author,
        "t": rev.created_at.isoformat().replace("+00:00", "Z"),
    }


def publish_revisions(gw: Gateway, site: str, revisions: Iterable[ReferenceRevision]) -> None:
    for rev in revisions:
        gw.hub.publish(revision_message(site, rev))


# --------------------------------------------------------------------------- references


def _kind(kind: str) -> s.ReferenceKind:
    return "pole" if kind == "pole" else "plate"


def reference_public(rev: ReferenceRevision) -> s.ReferencePointPublic:
    return s.ReferencePointPublic(
        id=rev.ref_id,
        kind=_kind(rev.kind),
        x_mm=rev.x_mm,
        y_mm=rev.y_mm,
        facing_deg=rev.facing_deg,
        width_mm=rev.width_mm,
        radius_mm=rev.radius_mm,
        revision=rev.revision,
        source=rev.source,
        author=rev.author,
        updated_at=rev.created_at,
    )


def revision_public(rev: ReferenceRevision) -> s.ReferenceRevisionPublic:
    return s.ReferenceRevisionPublic(
        id=rev.ref_id,
        revision=rev.revision,
        deleted=rev.deleted,
        kind=_kind(rev.kind),
        x_mm=rev.x_mm,
        y_mm=rev.y_mm,
        facing_deg=rev.facing_deg,
        width_mm=rev.width_mm,
        radius_mm=rev.radius_mm,
        source=rev.source,
        author=rev.author,
        note=rev.note,
        created_at=rev.created_at,
    )


async def list_references(db: AsyncSession, site: str) -> list[s.ReferencePointPublic]:
    row = await repo.get_site(db, site)
    return [reference_public(r) for r in await repo.current_references(db, row.id)]


async def get_reference(db: AsyncSession, site: str, ref_id: str) -> ReferenceRevision:
    row = await repo.get_site(db, site)
    for rev in await repo.current_references(db, row.id):
        if rev.ref_id == ref_id:
            return rev
    raise NotFoundError(f"no reference point {ref_id!r} at site {site!r}")


def _valid_site(site: Site, what: str) -> None:
    """SiteError (422) naming every problem the site would have after ``what``."""
    problems = site_document_problems(_document_of(site))
    if problems:
        raise SiteError(f"{what} would make the site invalid:\n" + "\n".join(map(str, problems)))


def _document_of(site: Site) -> dict[str, Any]:
    # site_to_document validates too, raising on the first problem list; this keeps the
    # document so the caller can phrase the problems as the consequence of its change.
    try:
        return site_to_document(site)
    except SiteError:
        doc: dict[str, Any] = {"name": site.name, "reference_points": []}
        for r in site.reference_points:
            ref: dict[str, Any] = {"id": r.id, "kind": r.kind, "x": r.x, "y": r.y}
            for key, value in (
                ("facing_deg", r.facing_deg),
                ("width_mm", r.width_mm),
                ("radius_mm", r.radius_mm),
            ):
                if value is not None:
                    ref[key] = value
            doc["reference_points"].append(ref)
        if site.outline is not None:
            doc["outline"] = [[x, y] for x, y in site.outline]
        doc["calibration_points"] = [
            {"id": c.id, "x": c.x, "y": c.y} for c in site.calibration_points
        ]
        return doc


def _kind_fields(ref: ReferencePoint, given: set[str]) -> None:
    """UsageError (422) for a field the reference's kind does not have."""
    wrong = {"radius_mm"} if ref.kind == "plate" else {"facing_deg", "width_mm"}
    bad = sorted(f for f in wrong & given if getattr(ref, f) is not None)
    if bad:
        raise UsageError(f"{', '.join(bad)}: not allowed for a {ref.kind}")
    if ref.kind == "plate" and ref.facing_deg is None:
        raise UsageError("facing_deg: required for a plate")
    if ref.kind == "pole" and ref.radius_mm is None:
        raise UsageError("radius_mm: required for a pole")


async def create_reference(
    db: AsyncSession, site: str, body: s.ReferencePointCreate, *, author: str
) -> ReferenceRevision:
    row = await repo.get_site(db, site)
    current = await repo.load_site(db, site)
    if any(r.id == body.id for r in current.reference_points):
        raise ConflictError(f"reference point {body.id!r} exists at site {site!r} (PATCH it)")
    ref = ReferencePoint(
        id=body.id,
        x=body.x_mm,
        y=body.y_mm,
        kind=body.kind,
        facing_deg=body.facing_deg,
        width_mm=body.width_mm,
        radius_mm=body.radius_mm,
    )
    _kind_fields(ref, body.model_fields_set)
    _valid_site(
        replace(current, reference_points=(*current.reference_points, ref)),
        f"adding reference point {body.id!r}",
    )
    return await repo.add_reference_revision(
        db,
        row.id,
        ref.id,
        kind=ref.kind,
        x_mm=ref.x,
        y_mm=ref.y,
        facing_deg=ref.facing_deg,
        width_mm=ref.width_mm,
        radius_mm=ref.radius_mm,
        source="user",
        author=author,
        note=body.note,
    )


async def update_reference(
    db: AsyncSession, site: str, ref_id: str, body: s.ReferencePointUpdate, *, author: str
) -> ReferenceRevision:
    row = await repo.get_site(db, site)
    current = await repo.load_site(db, site)
    index = next((i for i, r in enumerate(current.reference_points) if r.id == ref_id), None)
    if index is None:
        raise NotFoundError(f"no reference point {ref_id!r} at site {site!r}")
    old = current.reference_points[index]
    given = body.model_fields_set - {"note"}
    for required in ("kind", "x_mm", "y_mm"):
        if required in given and getattr(body, required) is None:
            raise UsageError(f"{required}: must not be null")
    changes: dict[str, Any] = {}
    if body.kind is not None and body.kind != old.kind:
        # A new kind drops the old kind's fields: a plate's facing means nothing on a pole.
        changes.update(kind=body.kind, facing_deg=None, width_mm=None, radius_mm=None)
    for field, attr in (("x_mm", "x"), ("y_mm", "y")):
        if field in given:
            changes[attr] = getattr(body, field)
    for field in ("facing_deg", "width_mm", "radius_mm"):
        if field in given:
            changes[field] = getattr(body, field)
    ref = replace(old, **changes)
    _kind_fields(ref, given)
    refs = list(current.reference_points)
    refs[index] = ref
    _valid_site(replace(current, reference_points=tuple(refs)), f"this change of {ref_id!r}")
    if ref == old:
        raise ConflictError(f"reference point {ref_id!r} has these values already")
    return await repo.add_reference_revision(
        db,
        row.id,
        ref_id,
        kind=ref.kind,
        x_mm=ref.x,
        y_mm=ref.y,
        facing_deg=ref.facing_deg,
        width_mm=ref.width_mm,
        radius_mm=ref.radius_mm,
        source="user",
        author=author,
        note=body.note,
    )


async def delete_reference(
    db: AsyncSession, site: str, ref_id: str, *, author: str
) -> ReferenceRevision:
    row = await repo.get_site(db, site)
    current = await repo.load_site(db, site)
    if not any(r.id == ref_id for r in current.reference_points):
        raise NotFoundError(f"no reference point {ref_id!r} at site {site!r}")
    rest = tuple(r for r in current.reference_points if r.id != ref_id)
    try:
        _valid_site(replace(current, reference_points=rest), f"deleting {ref_id!r}")
    except SiteError as exc:
        raise ConflictError(str(exc)) from exc
    return await repo.delete_reference(db, row.id, ref_id, source="user", author=author)


async def reference_revisions(
    db: AsyncSession, site: str, ref_id: str | None
) -> list[s.ReferenceRevisionPublic]:
    row = await repo.get_site(db, site)
    revs = await repo.reference_history(db, row.id, ref_id)
    if ref_id is not None and not revs:
        raise NotFoundError(f"no reference point {ref_id!r} at site {site!r}, ever")
    return [revision_public(r) for r in revs]


# --------------------------------------------------------------------------- calibrations


def calibration_public(
    row: CalibrationDocumentRow, site: str, in_force: int | None
) -> s.CalibrationPublic:
    return s.CalibrationPublic(
        id=row.id,
        site=site,
        label=row.label,
        method=row.method,
        sha256=row.sha256,
        source=row.source,
        author=row.author,
        created_at=row.created_at,
        in_force=row.id == in_force,
    )


def _fit(calibration: Calibration, site: Site) -> list[str]:
    """Warnings of applying ``calibration`` to ``site``; a mismatch is a 409 with its reason."""
    try:
        _, warnings = calibration_for_site(calibration, site)
    except CalibrationMismatchError as exc:
        raise ConflictError(f"the calibration does not fit site {site.name!r}: {exc}") from exc
    return list(warnings)


async def _in_force_id(db: AsyncSession, site_id: int) -> int | None:
    cal = await repo.calibration_in_force(db, site_id)
    return None if cal is None else cal.id


async def upload_calibration(
    db: AsyncSession, site: str, body: bytes, *, label: str | None, author: str
) -> s.CalibrationUploaded:
    if len(body) > limits.MAX_CALIBRATION_DOCUMENT_BYTES:
        raise UsageError("body: over the calibration document limit")
    row = await repo.get_site(db, site)
    calibration = parse_calibration_bytes(body, source="body")
    warnings = _fit(calibration, await repo.load_site(db, site))
    # Stored as uploaded (parsed once more: parse_calibration_bytes has accepted it whole).
    document = json.loads(body.decode("utf-8-sig"))
    cal = await repo.add_calibration(
        db,
        row.id,
        document,
        label=label or f"upload {datetime.now(UTC):%Y-%m-%d %H:%M:%S}Z",
        source="upload",
        author=author,
    )
    return s.CalibrationUploaded(
        calibration=calibration_public(cal, site, await _in_force_id(db, row.id)),
        warnings=warnings,
    )


async def list_calibrations(db: AsyncSession, site: str) -> list[s.CalibrationPublic]:
    row = await repo.get_site(db, site)
    in_force = await _in_force_id(db, row.id)
    return [calibration_public(c, site, in_force) for c in await repo.list_calibrations(db, row.id)]


async def _site_calibration(
    db: AsyncSession, site: str, calibration_id: int
) -> tuple[SiteRow, CalibrationDocumentRow]:
    row = await repo.get_site(db, site)
    cal = await repo.get_calibration(db, calibration_id)
    if cal.site_id != row.id:
        raise NotFoundError(f"no calibration {calibration_id} at site {site!r}")
    return row, cal


async def get_calibration(db: AsyncSession, site: str, calibration_id: int) -> s.CalibrationDetail:
    row, cal = await _site_calibration(db, site, calibration_id)
    public = calibration_public(cal, site, await _in_force_id(db, row.id))
    return s.CalibrationDetail(**public.model_dump(), document=cal.document)


async def apply_calibration(
    gw: Gateway, db: AsyncSession, site: str, calibration_id: int | None, *, author: str
) -> s.CalibrationApplied:
    """Put a calibration in force (None: withdraw it). Nodes connected now keep the one
    they started with until they reconnect (the engine's state belongs to its calibration)."""
    row = await repo.get_site(db, site)
    warnings: list[str] = []
    if calibration_id is not None:
        _, cal = await _site_calibration(db, site, calibration_id)
        try:
            calibration = Calibration.from_document(cal.document)
        except CalibrationError as exc:
            raise ConflictError(
                f"calibration {calibration_id} is no longer readable: {exc}"
            ) from exc
        warnings = _fit(calibration, await repo.load_site(db, site))
    app = await repo.apply_calibration(db, row.id, calibration_id, author=author)
    pending = sorted(
        name
        for name, session in gw.nodes.sessions.items()
        if session.ctx.site_id == row.id and session.ctx.calibration_id != calibration_id
    )
    return s.CalibrationApplied(
        site=site,
        calibration_id=calibration_id,
        applied_at=app.applied_at,
        warnings=warnings,
        pending_nodes=pending,
    )


# --------------------------------------------------------------------------- calibration runs


def _parse_time(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text)


async def _point_progress(
    db: AsyncSession,
    node_id: int | None,
    *,
    point: CalibrationPoint | None,
    refs: Mapping[str, ReferencePoint],
    start: datetime,
    end: datetime | None,
) -> tuple[int, list[s.RunReferencePublic]]:
    """Scans and per-reference ranges and residuals of a node at ``point`` over [start, end)."""
    if node_id is None:
        return 0, []
    start_us = repo.to_us(start)
    end_us = repo.to_us(end) if end is not None else None
    scans, _ = await repo.measurement_counts(db, node_id, start_us, end_us)
    out = []
    for st in await repo.measurement_stats(db, node_id, start_us, end_us):
        ref = refs.get(st.ref_id)
        expected = (
            None if ref is None or point is None else math.hypot(ref.x - point.x, ref.y - point.y)
        )
        out.append(
            s.RunReferencePublic(
                ref=st.ref_id,
                ranges=st.ranges,
                range_mm=st.mean_mm,
                range_sd_mm=st.sd_mm,
                expected_mm=expected,
                residual_mm=None if expected is None else st.mean_mm - expected,
                pose_residual_mm=st.mean_pose_residual_mm,
            )
        )
    return scans, out


async def run_public(
    gw: Gateway, db: AsyncSession, run: CalibrationRunRow, *, warnings: Sequence[str] = ()
) -> s.CalibrationRunPublic:
    """A run with its progress: scans per point, and per reference the ranges and their
    residual against the calibration point, from the range measurements the node's session
    stored (written within ``write_interval_s`` of their revolution)."""
    site = await db.get(SiteRow, run.site_id)
    node = None if run.node_id is None else await db.get(NodeRow, run.node_id)
    model = None if site is None else await repo.load_site(db, site.name)
    refs = {} if model is None else {r.id: r for r in model.reference_points}
    marks = {} if model is None else {c.id: c for c in model.calibration_points}
    points = []
    total = 0
    for p in run.points:
        start = _parse_time(p["started_at"])
        assert start is not None  # run_progress always stamps it
        end = _parse_time(p.get("finished_at"))
        mark = marks.get(p["point"])
        per_ref: list[s.RunReferencePublic] = []
        if end is None and run.status == "running":
            scans, per_ref = await _point_progress(
                db, run.node_id, point=mark, refs=refs, start=start, end=None
            )
        elif end is None:
            scans = int(p["scans"])
        else:
            scans, per_ref = await _point_progress(
                db, run.node_id, point=mark, refs=refs, start=start, end=end
            )
        total += scans
        points.append(
            s.RunPointPublic(
                point=p["point"],
                started_at=start,
                finished_at=end,
                scans=scans,
                observations={r.ref: r.ranges for r in per_ref},
                references=per_ref,
            )
        )
    status = run.status if run.status in ("running", "finished", "failed") else "cancelled"
    return s.CalibrationRunPublic(
        id=run.id,
        site="" if site is None else site.name,
        node=None if node is None else node.name,
        status=status,
        current_point=run.current_point,
        scans=total,
        points=points,
        node_connected=node is not None and node.name in gw.node_sockets,
        result_calibration_id=run.result_calibration_id,
        error=run.error,
        warnings=list(warnings),
        author=run.author,
        started_at=run.started_at,
        finished_at=run.finished_at,
    )


async def site_run(db: AsyncSession, site: str, run_id: int) -> CalibrationRunRow:
    row = await repo.get_site(db, site)
    run = await repo.get_run(db, run_id)
    if run.site_id != row.id:
        raise NotFoundError(f"no calibration run {run_id} at site {site!r}")
    return run


def _point_of(site: Site, point: str) -> None:
    if not any(p.id == point for p in site.calibration_points):
        known = ", ".join(p.id for p in site.calibration_points) or "none"
        raise UsageError(
            f"point: {point!r} is not a calibration point of site {site.name!r} (known: {known})"
        )


async def start_run(
    db: AsyncSession, site: str, body: s.CalibrationRunCreate, *, author: str
) -> CalibrationRunRow:
    row = await repo.get_site(db, site)
    _point_of(await repo.load_site(db, site), body.point)
    node = await repo.get_node(db, body.node)
    if node.site_id != row.id:
        raise ConflictError(f"node {body.node!r} is not assigned to site {site!r}")
    for other in await repo.list_runs(db, row.id):
        if other.status == "running" and other.node_id == node.id:
            raise ConflictError(f"node {body.node!r} is in calibration run {other.id} already")
    run = await repo.start_run(db, row.id, node.id, point=body.point, author=author)
    return await repo.run_progress(db, run.id, point=body.point, scans=0)


async def _close_point(gw: Gateway, db: AsyncSession, run: CalibrationRunRow) -> None:
    """Close the run's open point, recording its scans (everything accepted is counted)."""
    if run.current_point is None:
        return
    await gw.writer.flush()
    entry = next(p for p in run.points if p["point"] == run.current_point and not p["finished_at"])
    start = _parse_time(entry["started_at"])
    assert start is not None
    assert run.node_id is not None  # a running run has its node
    scans, _ = await repo.measurement_counts(
        db, run.node_id, repo.to_us(start), repo.to_us(datetime.now(UTC))
    )
    await repo.run_progress(db, run.id, point=run.current_point, scans=scans, finished_point=True)


async def next_point(
    gw: Gateway, db: AsyncSession, site: str, run_id: int, point: str
) -> CalibrationRunRow:
    run = await site_run(db, site, run_id)
    if run.status != "running":
        raise ConflictError(f"calibration run {run_id} is {run.status}")
    _point_of(await repo.load_site(db, site), point)
    if run.current_point == point:
        return run
    await _close_point(gw, db, run)
    return await repo.run_progress(db, run.id, point=point, scans=0)


async def cancel_run(gw: Gateway, db: AsyncSession, site: str, run_id: int) -> CalibrationRunRow:
    run = await site_run(db, site, run_id)
    if run.status != "running":
        raise ConflictError(f"calibration run {run_id} is {run.status} already")
    await _close_point(gw, db, run)
    return await repo.finish_run(db, run.id, status="cancelled")


async def _captures(db: AsyncSession, site: Site, run: CalibrationRunRow) -> list[PointCapture]:
    """Each visited point's ranges, as the engine measured them while the node stood there,
    screened by :func:`consensus`; CalibrationError when the node's own fixes put it away
    from the point (the wrong mark, or a run driven out of step with the node)."""
    assert run.node_id is not None
    index = {r.id: i for i, r in enumerate(site.reference_points)}
    by_point: dict[str, list[RangeObservation]] = {}
    fixes: dict[str, list[tuple[float, float]]] = {}
    for p in run.points:
        start = _parse_time(p["started_at"])
        end = _parse_time(p.get("finished_at"))
        assert start is not None and end is not None  # every point is closed before this
        lo, hi = repo.to_us(start), repo.to_us(end)
        obs = by_point.setdefault(p["point"], [])
        for m in await repo.measurements_between(db, run.node_id, lo, hi):
            i = index.get(m.ref_id)
            if i is None or m.range_mm is None or m.x2_angle_deg is None or m.sigma_mm is None:
                continue
            obs.append(
                RangeObservation(
                    ref_index=i,
                    t_s=m.t_us * 1e-6,
                    range_mm=m.range_mm,
                    x2_angle_deg=m.x2_angle_deg,
                    sigma_mm=m.sigma_mm,
                    sigma_angle_deg=math.nan,  # not stored; the calibration does not use it
                    n_samples=m.n_samples or 0,
                    fit_rms_mm=math.nan,
                )
            )
        page = await repo.pose_history(db, run.node_id, start_us=lo, end_us=hi, limit=10_000)
        fixes.setdefault(p["point"], []).extend(
            (q.x_mm, q.y_mm) for q in page.poses if q.x_mm is not None and q.y_mm is not None
        )
    captures = []
    for point_id, obs in by_point.items():
        if not obs:
            raise CalibrationError(f"point {point_id}: no reference range was collected there")
        xy = fixes[point_id]
        if xy:
            median = (float(np.median([x for x, _ in xy])), float(np.median([y for _, y in xy])))
            check_capture_position(site, point_id, f"run {run.id}", median)
        kept, _ = consensus(obs)
        cp = site.calibration_point(point_id)
        captures.append(PointCapture(point_id, cp.x, cp.y, tuple(kept), sources=(f"run {run.id}",)))
    return captures


async def finish_run(
    gw: Gateway,
    db: AsyncSession,
    site: str,
    run_id: int,
    body: s.CalibrationRunFinish,
    *,
    author: str,
) -> tuple[CalibrationRunRow, list[str]]:
    """Compute the calibration from what the run collected and keep it (source ``run``).

    A calibration that cannot be computed (too few points or ranges) is a 409 and the run
    stays running: collect more and finish again, or cancel it."""
    run = await site_run(db, site, run_id)
    if run.status != "running":
        raise ConflictError(f"calibration run {run_id} is {run.status} already")
    if run.node_id is None:
        raise ConflictError(f"calibration run {run_id}: its node was deleted")
    await _close_point(gw, db, run)
    site_model = await repo.load_site(db, site)
    try:
        captures = await _captures(db, site_model, run)
        # The joint solver takes up to seconds: off the event loop.
        calibration = await asyncio.to_thread(calibrate, site_model, captures, method=body.method)
    except CalibrationError as exc:
        raise ConflictError(
            f"calibration run {run_id}: no calibration from what was collected: {exc} "
            "(collect more at more points and finish again, or cancel the run)"
        ) from exc
    row = await repo.get_site(db, site)
    cal = await repo.add_calibration(
        db,
        row.id,
        calibration.to_document(),
        label=body.label or f"run {run_id}",
        source="run",
        author=author,
    )
    done = await repo.finish_run(db, run.id, result_calibration_id=cal.id)
    warnings = list(calibration.warnings)
    if body.apply:
        applied = await apply_calibration(gw, db, site, cal.id, author=author)
        warnings += applied.warnings
    return done, warnings


async def apply_run(
    gw: Gateway, db: AsyncSession, site: str, run_id: int, *, author: str
) -> s.CalibrationApplied:
    run = await site_run(db, site, run_id)
    if run.result_calibration_id is None:
        raise ConflictError(f"calibration run {run_id} has no result ({run.status})")
    return await apply_calibration(gw, db, site, run.result_calibration_id, author=author)


# --------------------------------------------------------------------------- nodes


def node_public(row: NodeRow, sites: dict[int, str]) -> s.NodePublic:
    status = row.status if row.status in ("registered", "online", "offline") else "disabled"
    return s.NodePublic(
        id=row.name,
        site=None if row.site_id is None else sites.get(row.site_id),
        heading_deg=row.heading_deg,
        status=status,
        has_token=row.token_hash is not None,
        token_created_at=row.token_created_at,
        created_at=row.created_at,
        last_seen_at=row.last_seen_at,
    )


async def site_names(db: AsyncSession) -> dict[int, str]:
    return {r.id: r.name for r in await repo.list_sites(db)}


def _live(gw: Gateway, name: str) -> s.NodeLive | None:
    session = gw.nodes.sessions.get(name)
    if session is None:
        return None
    msg = session.status_message("online")
    keys = set(s.NodeLive.model_fields) - {"connected"}
    return s.NodeLive(connected=name in gw.node_sockets, **{k: msg[k] for k in keys if k in msg})


def pose_public(row: PoseRow, node: str, site: str | None) -> s.PosePublic:
    cov = None if row.cov_xx is None else [row.cov_xx, row.cov_xy, row.cov_yy]
    return s.PosePublic(
        node=node,
        site=site,
        t=repo.from_us(row.t_us),
        t_us=row.t_us,
        revolution=row.revolution,
        x_mm=row.x_mm,
        y_mm=row.y_mm,
        heading_deg=row.heading_deg,
        sigma_mm=row.sigma_mm,
        cov_mm2=cov,
        refs_used=[str(r) for r in row.refs_used],
        residual_rms_mm=row.residual_rms_mm if row.x_mm is not None else None,
        quality=row.quality,
    )


async def node_detail(gw: Gateway, db: AsyncSession, name: str) -> s.NodeDetail:
    row = await repo.get_node(db, name)
    sites = await site_names(db)
    latest = await repo.latest_poses(db, node_ids=[row.id])
    last = None
    if latest:
        p = latest[0]
        last = pose_public(p, row.name, None if p.site_id is None else sites.get(p.site_id))
    return s.NodeDetail(
        **node_public(row, sites).model_dump(), live=_live(gw, name), last_pose=last
    )


async def register_node(db: AsyncSession, body: s.NodeCreate, token_hash: str) -> NodeRow:
    site_id = None if body.site is None else (await repo.get_site(db, body.site)).id
    return await repo.register_node(
        db, body.id, token_hash, site_id=site_id, heading_deg=body.heading_deg
    )


async def update_node(db: AsyncSession, name: str, body: s.NodeUpdate) -> NodeRow:
    row = await repo.get_node(db, name)
    if "site" in body.model_fields_set:
        row.site_id = None if body.site is None else (await repo.get_site(db, body.site)).id
    if "heading_deg" in body.model_fields_set:
        row.heading_deg = body.heading_deg
    await db.flush()
    return row


async def close_node_socket(gw: Gateway, name: str, reason: str) -> None:
    """Close a node's live stream (after its token changed or it was deleted): a node
    reconnects at once after a normal close and then meets the new credentials."""
    close = gw.node_sockets.get(name)
    if close is not None:
        await close(1000, reason)


# --------------------------------------------------------------------------- poses


def _us_of(t: datetime) -> int:
    return repo.to_us(t if t.tzinfo is not None else t.replace(tzinfo=UTC))


def time_range(
    start: datetime | None, end: datetime | None, start_us: int | None, end_us: int | None
) -> tuple[int | None, int | None]:
    """A query's time bounds as µs since the epoch, ``start <= t < end``: ISO bounds (UTC
    when they have no offset) and µs bounds together give the narrower range."""
    los = [v for v in (None if start is None else _us_of(start), start_us) if v is not None]
    his = [v for v in (None if end is None else _us_of(end), end_us) if v is not None]
    return (max(los) if los else None), (min(his) if his else None)


async def latest_poses(db: AsyncSession, site: str | None) -> list[s.PosePublic]:
    site_id = None if site is None else (await repo.get_site(db, site)).id
    sites = await site_names(db)
    nodes = {n.id: n.name for n in await repo.list_nodes(db)}
    return [
        pose_public(p, nodes[p.node_id], None if p.site_id is None else sites.get(p.site_id))
        for p in await repo.latest_poses(db, site_id=site_id)
    ]


async def pose_page(
    db: AsyncSession,
    node: str,
    *,
    start_us: int | None,
    end_us: int | None,
    limit: int,
    cursor: str | None,
    every_us: int | None,
) -> s.PosePage:
    row = await repo.get_node(db, node)
    sites = await site_names(db)
    page = await repo.pose_history(
        db, row.id, start_us=start_us, end_us=end_us, limit=limit, cursor=cursor, every_us=every_us
    )
    return s.PosePage(
        poses=[
            pose_public(p, row.name, None if p.site_id is None else sites.get(p.site_id))
            for p in page.poses
        ],
        next_cursor=page.next_cursor,
    )


EXPORT_PAGE = 2000
"""Poses read per database round trip of an export (each in its own short transaction)."""

CSV_COLUMNS = (
    "t", "t_us", "node", "site", "revolution", "x_mm", "y_mm", "heading_deg", "sigma_mm",
    "cov_xx", "cov_xy", "cov_yy", "quality", "refs_used",
)  # fmt: skip


def _csv_cell(value: object) -> str:
    if value is None:
        return ""
    text = str(value)
    if any(c in text for c in ',"\r\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


def _iso(t_us: int) -> str:
    return repo.from_us(t_us).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _csv_row(p: PoseRow, node: str, site: str | None) -> str:
    cells = (
        _iso(p.t_us), p.t_us, node, site, p.revolution, p.x_mm, p.y_mm, p.heading_deg,
        p.sigma_mm, p.cov_xx, p.cov_xy, p.cov_yy, p.quality, " ".join(map(str, p.refs_used)),
    )  # fmt: skip
    return ",".join(_csv_cell(c) for c in cells) + "\r\n"


def _feature(p: PoseRow, node: str, site: str | None) -> dict[str, Any]:
    geometry = (
        None
        if p.x_mm is None or p.y_mm is None
        else {"type": "Point", "coordinates": [p.x_mm, p.y_mm]}
    )
    return {
        "type": "Feature",
        "geometry": geometry,
        "properties": {
            "node": node,
            "site": site,
            "t": _iso(p.t_us),
            "t_us": p.t_us,
            "quality": p.quality,
            "sigma": p.sigma_mm,
            "heading_deg": p.heading_deg,
            "refs": [str(r) for r in p.refs_used],
        },
    }


def _site_of(p: PoseRow, sites: dict[int, str]) -> str | None:
    return None if p.site_id is None else sites.get(p.site_id)


async def export_poses(
    sessions: async_sessionmaker[AsyncSession],
    node_id: int,
    node: str,
    sites: dict[int, str],
    fmt: Literal["csv", "geojson"],
    *,
    start_us: int | None,
    end_us: int | None,
    every_us: int | None,
) -> AsyncIterator[bytes]:
    """The export's body, a page of poses at a time: memory stays bounded by
    :data:`EXPORT_PAGE` whatever the range, and no transaction stays open between pages."""
    if fmt == "csv":
        yield (",".join(CSV_COLUMNS) + "\r\n").encode()
    else:
        head = {
            "type": "FeatureCollection",
            # RFC 7946 foreign member: the coordinates are the site's room frame in mm, not
            # longitude and latitude (GIS tools need a local CRS to display them).
            "lidar_ips": {"frame": "site room frame", "units": "mm", "node": node},
        }
        text = json.dumps(head, separators=(",", ":"))
        yield (text[:-1] + ',"features":[').encode()
    cursor: str | None = None
    first = True
    while True:
        async with sessions() as db:
            await reading(db)
            page = await repo.pose_history(
                db,
                node_id,
                start_us=start_us,
                end_us=end_us,
                limit=EXPORT_PAGE,
                cursor=cursor,
                every_us=every_us,
            )
        if fmt == "csv":
            chunk = "".join(_csv_row(p, node, _site_of(p, sites)) for p in page.poses)
        else:
            parts = [
                json.dumps(_feature(p, node, _site_of(p, sites)), separators=(",", ":"))
                for p in page.poses
            ]
            chunk = ("" if first or not parts else ",") + ",".join(parts)
            first = first and not parts
        if chunk:
            yield chunk.encode()
        if page.next_cursor is None:
            break
        cursor = page.next_cursor
    if fmt == "geojson":
        yield b"]}"


async def list_runs(gw: Gateway, db: AsyncSession, site: str) -> list[s.CalibrationRunPublic]:
    row = await repo.get_site(db, site)
    return [await run_public(gw, db, r) for r in await repo.list_runs(db, row.id)]
