"""The queries the API and the ingest call: typed async functions over one ``AsyncSession``.

Each function does its reads and writes in the caller's session and flushes; the caller
commits (a router's request, a command, the writer), so several calls can share one
transaction. Rows come back as ORM objects of :mod:`lidar_ips.storage.models` (sessions made
by :func:`lidar_ips.storage.database.session_maker` keep them readable after commit); the
API maps them to its own response models, never returning them directly.

Missing rows raise :class:`NotFoundError`, duplicates :class:`ConflictError`. Secrets
(node tokens, API keys) are never passed here: only their hashes (:func:`hash_secret`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import Select, and_, delete, func, or_, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError
from sqlalchemy.ext.asyncio import AsyncSession

from lidar_ips.core.site import CalibrationPoint, InitialPose, NodeConfig, ReferencePoint, Site
from lidar_ips.credentials import digest, matches
from lidar_ips.errors import ConflictError, NotFoundError, StorageError
from lidar_ips.storage.models import (
    API_ROLES,
    NODE_STATUSES,
    REVISION_SOURCES,
    RUN_STATUSES,
    ApiKeyRow,
    CalibrationApplication,
    CalibrationDocumentRow,
    CalibrationRunRow,
    EngineCheckpointRow,
    NodeRow,
    NodeSessionRow,
    PoseRow,
    RangeMeasurementRow,
    ReferenceRevision,
    SiteRow,
    utcnow,
)

_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
MAX_PAGE = 10_000
"""Most poses one history call returns."""


def hash_secret(secret: str) -> str:
    """SHA-256 hex of a node token or API key (:func:`lidar_ips.credentials.digest`)."""
    return digest(secret)


def secret_matches(secret: str, stored_hash: str | None) -> bool:
    """Whether ``secret`` hashes to ``stored_hash``, in time independent of where they differ."""
    return stored_hash is not None and matches(secret, stored_hash)


def to_us(t: datetime) -> int:
    """An aware datetime as integer µs since the epoch (the ``t_us`` columns)."""
    if t.tzinfo is None:
        raise ValueError("naive datetime: give an aware one")
    delta = t - _EPOCH
    return (delta.days * 86_400 + delta.seconds) * 1_000_000 + delta.microseconds


def from_us(t_us: int) -> datetime:
    """Inverse of :func:`to_us` (UTC)."""
    return _EPOCH + timedelta(microseconds=t_us)


def finite_or_none(value: float | None) -> float | None:
    """NaN and infinities as NULL (SQLite cannot store NaN; both backends must agree)."""
    if value is None or not math.isfinite(value):
        return None
    return float(value)


async def _flush(session: AsyncSession, what: str, *rows: object) -> None:
    """Add ``rows`` and flush in a savepoint: a conflict undoes only this step, so the
    caller's transaction stays usable (and says which row conflicted)."""
    try:
        async with session.begin_nested():
            session.add_all(rows)
    except IntegrityError as exc:
        raise ConflictError(f"{what} conflicts with an existing row") from exc


# --------------------------------------------------------------------------- sites


async def get_site(session: AsyncSession, name: str) -> SiteRow:
    row = await session.scalar(select(SiteRow).where(SiteRow.name == name))
    if row is None:
        raise NotFoundError(f"no site {name!r}")
    return row


async def list_sites(session: AsyncSession) -> list[SiteRow]:
    return list(await session.scalars(select(SiteRow).order_by(SiteRow.name)))


async def delete_site(session: AsyncSession, name: str) -> None:
    """Delete a site with its references, calibrations and runs (nodes keep, unassigned)."""
    site = await get_site(session, name)
    await session.delete(site)
    await session.flush()


def _ref_fields(ref: ReferencePoint) -> dict[str, Any]:
    return {
        "kind": ref.kind,
        "x_mm": float(ref.x),
        "y_mm": float(ref.y),
        "facing_deg": ref.facing_deg,
        "width_mm": ref.width_mm,
        "radius_mm": ref.radius_mm,
    }


def _rev_fields(rev: ReferenceRevision) -> dict[str, Any]:
    return {
        "kind": rev.kind,
        "x_mm": rev.x_mm,
        "y_mm": rev.y_mm,
        "facing_deg": rev.facing_deg,
        "width_mm": rev.width_mm,
        "radius_mm": rev.radius_mm,
    }


async def import_site(
    session: AsyncSession, site: Site, *, author: str | None = None
) -> tuple[SiteRow, int]:
    """Create a site from a validated :class:`Site`, or update the one of that name.

    Reference points that are new or differ get a revision with source ``document``; points
    the document no longer has get a ``deleted`` revision; unchanged ones get none. Nodes of
    the document are created (without a token: ``register_node`` gives one) or their
    heading and initial pose updated. Returns the site and the number of revisions made.
    """
    row = await session.scalar(select(SiteRow).where(SiteRow.name == site.name))
    outline = None if site.outline is None else [[x, y] for x, y in site.outline]
    points = [{"id": p.id, "x": p.x, "y": p.y} for p in site.calibration_points]
    if row is None:
        row = SiteRow(name=site.name, outline=outline, calibration_points=points)
        await _flush(session, f"site {site.name!r}", row)
    else:
        row.outline = outline
        row.calibration_points = points
        row.updated_at = utcnow()
    current = {r.ref_id: r for r in await current_references(session, row.id)}
    made = 0
    for ref in site.reference_points:
        old = current.pop(ref.id, None)
        if old is not None and _rev_fields(old) == _ref_fields(ref):
            continue
        await add_reference_revision(
            session, row.id, ref.id, source="document", author=author, **_ref_fields(ref)
        )
        made += 1
    for ref_id in current:
        await delete_reference(session, row.id, ref_id, source="document", author=author)
        made += 1
    for node in site.nodes:
        existing = await session.scalar(select(NodeRow).where(NodeRow.name == node.id))
        if existing is None:
            existing = NodeRow(name=node.id, status="registered")
            session.add(existing)
        existing.site_id = row.id
        existing.heading_deg = node.heading_deg
        existing.initial_x_mm = None if node.initial is None else node.initial.x
        existing.initial_y_mm = None if node.initial is None else node.initial.y
    await _flush(session, f"site {site.name!r}")
    return row, made


async def load_site(session: AsyncSession, name: str) -> Site:
    """The site as the core sees it: current references (in their order), nodes, points."""
    row = await get_site(session, name)
    refs = await current_references(session, row.id)
    nodes = await session.scalars(
        select(NodeRow).where(NodeRow.site_id == row.id).order_by(NodeRow.name)
    )
    return Site(
        name=row.name,
        reference_points=tuple(
            ReferencePoint(
                id=r.ref_id,
                x=r.x_mm,
                y=r.y_mm,
                kind="pole" if r.kind == "pole" else "plate",
                facing_deg=r.facing_deg,
                width_mm=r.width_mm,
                radius_mm=r.radius_mm,
            )
            for r in refs
        ),
        outline=None if row.outline is None else tuple((x, y) for x, y in row.outline),
        nodes=tuple(
            NodeConfig(
                id=n.name,
                heading_deg=n.heading_deg,
                initial=None
                if n.initial_x_mm is None or n.initial_y_mm is None
                else InitialPose(n.initial_x_mm, n.initial_y_mm),
            )
            for n in nodes
        ),
        calibration_points=tuple(
            CalibrationPoint(id=p["id"], x=p["x"], y=p["y"]) for p in row.calibration_points
        ),
    )


# --------------------------------------------------------------------------- references


def _latest_revisions(site_id: int) -> Select[ReferenceRevision]:
    newest = (
        select(ReferenceRevision.ref_id, func.max(ReferenceRevision.revision).label("rev"))
        .where(ReferenceRevision.site_id == site_id)
        .group_by(ReferenceRevision.ref_id)
        .subquery()
    )
    return (
        select(ReferenceRevision)
        .join(
            newest,
            and_(
                ReferenceRevision.ref_id == newest.c.ref_id,
                ReferenceRevision.revision == newest.c.rev,
            ),
        )
        .where(ReferenceRevision.site_id == site_id)
    )


async def current_references(session: AsyncSession, site_id: int) -> list[ReferenceRevision]:
    """The latest revision of every reference point not deleted, in site order."""
    rows = await session.scalars(
        _latest_revisions(site_id)
        .where(ReferenceRevision.deleted.is_(False))
        .order_by(ReferenceRevision.position)
    )
    return list(rows)


async def add_reference_revision(
    session: AsyncSession,
    site_id: int,
    ref_id: str,
    *,
    kind: str,
    x_mm: float,
    y_mm: float,
    facing_deg: float | None = None,
    width_mm: float | None = None,
    radius_mm: float | None = None,
    source: str,
    author: str | None = None,
    note: str | None = None,
    deleted: bool = False,
) -> ReferenceRevision:
    """Append a revision of ``ref_id`` (a new point when it has none, or was deleted).

    The revision number is one more than the point's highest; two processes revising the
    same point at once collide on the unique (site, ref, revision) and one gets
    :class:`ConflictError` (retry it).
    """
    if source not in REVISION_SOURCES:
        raise StorageError(f"revision source must be one of {REVISION_SOURCES}, got {source!r}")
    if kind not in ("plate", "pole"):
        raise StorageError(f"reference kind must be plate or pole, got {kind!r}")
    last = await session.scalar(
        select(ReferenceRevision)
        .where(ReferenceRevision.site_id == site_id, ReferenceRevision.ref_id == ref_id)
        .order_by(ReferenceRevision.revision.desc())
        .limit(1)
    )
    if last is not None:
        position = last.position
    else:
        top = await session.scalar(
            select(func.max(ReferenceRevision.position)).where(ReferenceRevision.site_id == site_id)
        )
        position = 0 if top is None else top + 1
    row = ReferenceRevision(
        site_id=site_id,
        ref_id=ref_id,
        revision=1 if last is None else last.revision + 1,
        position=position,
        kind=kind,
        x_mm=float(x_mm),
        y_mm=float(y_mm),
        facing_deg=facing_deg,
        width_mm=width_mm,
        radius_mm=radius_mm,
        deleted=deleted,
        source=source,
        author=author,
        note=note,
    )
    await _flush(session, f"reference {ref_id!r} revision", row)
    return row


async def delete_reference(
    session: AsyncSession,
    site_id: int,
    ref_id: str,
    *,
    source: str = "user",
    author: str | None = None,
    note: str | None = None,
) -> ReferenceRevision:
    """Append a ``deleted`` revision (the history keeps every earlier one)."""
    last = await session.scalar(
        select(ReferenceRevision)
        .where(ReferenceRevision.site_id == site_id, ReferenceRevision.ref_id == ref_id)
        .order_by(ReferenceRevision.revision.desc())
        .limit(1)
    )
    if last is None or last.deleted:
        raise NotFoundError(f"no reference point {ref_id!r}")
    return await add_reference_revision(
        session,
        site_id,
        ref_id,
        source=source,
        author=author,
        note=note,
        deleted=True,
        **_rev_fields(last),
    )


async def reference_history(
    session: AsyncSession, site_id: int, ref_id: str | None = None
) -> list[ReferenceRevision]:
    """Every revision (of one point, or of the site), oldest first."""
    query = select(ReferenceRevision).where(ReferenceRevision.site_id == site_id)
    if ref_id is not None:
        query = query.where(ReferenceRevision.ref_id == ref_id)
    rows = await session.scalars(query.order_by(ReferenceRevision.id))
    return list(rows)


# --------------------------------------------------------------------------- calibrations


def document_sha256(document: Mapping[str, Any]) -> str:
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


async def add_calibration(
    session: AsyncSession,
    site_id: int,
    document: Mapping[str, Any],
    *,
    label: str,
    source: str = "upload",
    author: str | None = None,
) -> CalibrationDocumentRow:
    """Keep a calibration document (validated by the caller) for a site; not yet in force."""
    row = CalibrationDocumentRow(
        site_id=site_id,
        label=label,
        method=str(document.get("method", "")),
        document=dict(document),
        sha256=document_sha256(document),
        source=source,
        author=author,
    )
    await _flush(session, "calibration", row)
    return row


async def get_calibration(session: AsyncSession, calibration_id: int) -> CalibrationDocumentRow:
    row = await session.get(CalibrationDocumentRow, calibration_id)
    if row is None:
        raise NotFoundError(f"no calibration {calibration_id}")
    return row


async def list_calibrations(session: AsyncSession, site_id: int) -> list[CalibrationDocumentRow]:
    rows = await session.scalars(
        select(CalibrationDocumentRow)
        .where(CalibrationDocumentRow.site_id == site_id)
        .order_by(CalibrationDocumentRow.id)
    )
    return list(rows)


async def apply_calibration(
    session: AsyncSession, site_id: int, calibration_id: int | None, *, author: str | None = None
) -> CalibrationApplication:
    """Put a calibration of the site in force (None: run uncalibrated from now on)."""
    if calibration_id is not None:
        cal = await get_calibration(session, calibration_id)
        if cal.site_id != site_id:
            raise ConflictError(f"calibration {calibration_id} belongs to another site")
    row = CalibrationApplication(site_id=site_id, calibration_id=calibration_id, author=author)
    await _flush(session, "calibration application", row)
    return row


async def calibration_in_force(
    session: AsyncSession, site_id: int
) -> CalibrationDocumentRow | None:
    """The site's calibration now in force (its latest application), or None."""
    latest = await session.scalar(
        select(CalibrationApplication)
        .where(CalibrationApplication.site_id == site_id)
        .order_by(CalibrationApplication.id.desc())
        .limit(1)
    )
    if latest is None or latest.calibration_id is None:
        return None
    return await session.get(CalibrationDocumentRow, latest.calibration_id)


# --------------------------------------------------------------------------- nodes


async def get_node(session: AsyncSession, name: str) -> NodeRow:
    row = await session.scalar(select(NodeRow).where(NodeRow.name == name))
    if row is None:
        raise NotFoundError(f"no node {name!r}")
    return row


async def list_nodes(session: AsyncSession, site_id: int | None = None) -> list[NodeRow]:
    query = select(NodeRow).order_by(NodeRow.name)
    if site_id is not None:
        query = query.where(NodeRow.site_id == site_id)
    return list(await session.scalars(query))


async def delete_node(session: AsyncSession, name: str) -> None:
    """Delete a node with its sessions, poses, measurements and checkpoint (cascades)."""
    row = await get_node(session, name)
    await session.delete(row)
    await session.flush()


async def register_node(
    session: AsyncSession,
    name: str,
    token_hash: str,
    *,
    site_id: int | None = None,
    heading_deg: float | None = None,
) -> NodeRow:
    """Register a node with its token hash.

    A node known from a site document but never registered gets its token;
    a node that already has a token is a :class:`ConflictError` (rotate it instead).
    """
    row = await session.scalar(select(NodeRow).where(NodeRow.name == name))
    if row is not None and row.token_hash is not None:
        raise ConflictError(f"node {name!r} is registered already (rotate its token instead)")
    if row is None:
        row = NodeRow(name=name)
        session.add(row)
    row.token_hash = token_hash
    row.token_created_at = utcnow()
    row.status = "registered" if row.status == "disabled" else row.status
    if site_id is not None:
        row.site_id = site_id
    if heading_deg is not None:
        row.heading_deg = heading_deg
    await _flush(session, f"node {name!r}")
    return row


async def rotate_node_token(session: AsyncSession, name: str, token_hash: str) -> NodeRow:
    """Replace a node's token hash (the old token stops working at its next connection)."""
    row = await get_node(session, name)
    row.token_hash = token_hash
    row.token_created_at = utcnow()
    await session.flush()
    return row


async def set_node_status(
    session: AsyncSession, node_id: int, status: str, *, seen_at: datetime | None = None
) -> None:
    if status not in NODE_STATUSES:
        raise StorageError(f"node status must be one of {NODE_STATUSES}, got {status!r}")
    values: dict[str, Any] = {"status": status}
    if seen_at is not None:
        values["last_seen_at"] = seen_at
    await session.execute(update(NodeRow).where(NodeRow.id == node_id).values(**values))


# --------------------------------------------------------------------------- node sessions

SESSION_COUNTERS = (
    "frames",
    "duplicate_frames",
    "missing_frames",
    "bad_frames",
    "packets",
    "checksum_errors",
    "bytes",
    "revolutions",
)


async def open_session(
    session: AsyncSession,
    node_id: int,
    *,
    gateway: str,
    remote: str | None = None,
    protocol: str | None = None,
    firmware: str | None = None,
) -> NodeSessionRow:
    """Record a node's connection and mark it online."""
    row = NodeSessionRow(
        node_id=node_id, gateway=gateway, remote=remote, protocol=protocol, firmware=firmware
    )
    session.add(row)
    await session.flush()
    await set_node_status(session, node_id, "online", seen_at=row.connected_at)
    return row


async def update_session(
    session: AsyncSession,
    session_id: int,
    counters: Mapping[str, int],
    *,
    firmware: str | None = None,
) -> None:
    """Set a session's counters (totals since it opened; see :data:`SESSION_COUNTERS`)."""
    unknown = set(counters) - set(SESSION_COUNTERS)
    if unknown:
        raise StorageError(f"unknown session counters {sorted(unknown)}")
    values: dict[str, Any] = dict(counters)
    if firmware is not None:
        values["firmware"] = firmware
    if values:
        await session.execute(
            update(NodeSessionRow).where(NodeSessionRow.id == session_id).values(**values)
        )


async def close_session(
    session: AsyncSession,
    session_id: int,
    counters: Mapping[str, int],
    *,
    close_code: int | None = None,
    close_reason: str | None = None,
) -> None:
    """Record a disconnection with the final counters; the node goes offline."""
    await update_session(session, session_id, counters)
    now = utcnow()
    row = await session.get(NodeSessionRow, session_id)
    if row is None:
        raise NotFoundError(f"no node session {session_id}")
    row.disconnected_at = now
    row.close_code = close_code
    row.close_reason = None if close_reason is None else close_reason[:256]
    await session.flush()
    await set_node_status(session, row.node_id, "offline", seen_at=now)


async def node_sessions(
    session: AsyncSession, node_id: int, *, limit: int = 100
) -> list[NodeSessionRow]:
    """A node's sessions, newest first."""
    rows = await session.scalars(
        select(NodeSessionRow)
        .where(NodeSessionRow.node_id == node_id)
        .order_by(NodeSessionRow.connected_at.desc(), NodeSessionRow.id.desc())
        .limit(limit)
    )
    return list(rows)


# --------------------------------------------------------------------------- API keys


async def create_api_key(
    session: AsyncSession,
    *,
    name: str,
    prefix: str,
    key_hash: str,
    role: str,
    created_by: str | None = None,
) -> ApiKeyRow:
    if role not in API_ROLES:
        raise StorageError(f"role must be one of {API_ROLES}, got {role!r}")
    row = ApiKeyRow(name=name, prefix=prefix, key_hash=key_hash, role=role, created_by=created_by)
    await _flush(session, f"API key {prefix!r}", row)
    return row


async def find_api_key(session: AsyncSession, prefix: str) -> ApiKeyRow | None:
    """The key with that public prefix, revoked or not (the caller checks both)."""
    row: ApiKeyRow | None = await session.scalar(
        select(ApiKeyRow).where(ApiKeyRow.prefix == prefix)
    )
    return row


async def touch_api_key(session: AsyncSession, key_id: int, at: datetime | None = None) -> None:
    await session.execute(
        update(ApiKeyRow).where(ApiKeyRow.id == key_id).values(last_used_at=at or utcnow())
    )


async def revoke_api_key(session: AsyncSession, prefix: str) -> ApiKeyRow:
    row = await find_api_key(session, prefix)
    if row is None:
        raise NotFoundError(f"no API key {prefix!r}")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        await session.flush()
    return row


async def list_api_keys(session: AsyncSession) -> list[ApiKeyRow]:
    return list(await session.scalars(select(ApiKeyRow).order_by(ApiKeyRow.id)))


# --------------------------------------------------------------------------- poses


@dataclass(frozen=True)
class PosePage:
    """One page of a node's pose history; ``next_cursor`` None on the last page."""

    poses: list[PoseRow]
    next_cursor: str | None


def _cursor(row: PoseRow) -> str:
    return f"{row.t_us}.{row.id}"


def _parse_cursor(cursor: str) -> tuple[int, int]:
    try:
        t_text, id_text = cursor.split(".")
        return int(t_text), int(id_text)
    except ValueError as exc:
        raise StorageError(f"not a pose cursor: {cursor[:40]!r}") from exc


async def latest_poses(
    session: AsyncSession, *, site_id: int | None = None, node_ids: Sequence[int] | None = None
) -> list[PoseRow]:
    """The newest pose of every node (of a site, or of some nodes) that has one.

    One index probe per node (the correlated subquery walks ``ix_poses_node_id_t_us_id``
    backwards), not a scan of the history.
    """
    newest = (
        select(PoseRow.id)
        .where(PoseRow.node_id == NodeRow.id)
        .order_by(PoseRow.t_us.desc(), PoseRow.id.desc())
        .limit(1)
        .correlate(NodeRow)
        .scalar_subquery()
    )
    ids = select(newest).select_from(NodeRow)
    if site_id is not None:
        ids = ids.where(NodeRow.site_id == site_id)
    if node_ids is not None:
        ids = ids.where(NodeRow.id.in_(list(node_ids)))
    rows = await session.scalars(
        select(PoseRow).where(PoseRow.id.in_(ids)).order_by(PoseRow.node_id)
    )
    return list(rows)


async def pose_history(
    session: AsyncSession,
    node_id: int,
    *,
    start_us: int | None = None,
    end_us: int | None = None,
    limit: int = 1000,
    cursor: str | None = None,
    every_us: int | None = None,
) -> PosePage:
    """A node's poses with ``start_us <= t_us < end_us``, oldest first, a page at a time.

    ``cursor``: the previous page's ``next_cursor`` (keyset pagination: stable while new
    poses arrive). ``every_us``: decimation, the first pose of every ``every_us`` bucket of
    time (buckets aligned to the epoch, so pages of a decimated history line up).
    """
    if not 1 <= limit <= MAX_PAGE:
        raise StorageError(f"limit must be within 1..{MAX_PAGE}, got {limit}")
    if every_us is not None and every_us < 1:
        raise StorageError(f"decimation interval must be >= 1 us, got {every_us}")
    conds = [PoseRow.node_id == node_id]
    if start_us is not None:
        conds.append(PoseRow.t_us >= start_us)
    if end_us is not None:
        conds.append(PoseRow.t_us < end_us)
    if cursor is not None:
        t_c, id_c = _parse_cursor(cursor)
        if every_us is not None:
            # The next page starts at the next bucket: its first pose is the one kept.
            conds.append(PoseRow.t_us >= (t_c // every_us + 1) * every_us)
        else:
            conds.append(or_(PoseRow.t_us > t_c, and_(PoseRow.t_us == t_c, PoseRow.id > id_c)))
    if every_us is None:
        query = select(PoseRow).where(*conds)
    else:
        # Floor division of integers: integer division in SQL on both backends.
        bucket = PoseRow.t_us // every_us
        firsts = select(func.min(PoseRow.id)).where(*conds).group_by(bucket).scalar_subquery()
        query = select(PoseRow).where(PoseRow.id.in_(firsts))
    rows = list(await session.scalars(query.order_by(PoseRow.t_us, PoseRow.id).limit(limit + 1)))
    more = len(rows) > limit
    rows = rows[:limit]
    return PosePage(rows, _cursor(rows[-1]) if more and rows else None)


async def measurements_of(
    session: AsyncSession, node_id: int, t_us: int
) -> list[RangeMeasurementRow]:
    """The range measurements of the revolution whose pose is at ``(node_id, t_us)``."""
    rows = await session.scalars(
        select(RangeMeasurementRow)
        .where(RangeMeasurementRow.node_id == node_id, RangeMeasurementRow.t_us == t_us)
        .order_by(RangeMeasurementRow.id)
    )
    return list(rows)


async def purge_measurements(session: AsyncSession, before_us: int) -> int:
    """Delete range measurements older than ``before_us`` (retention); the count deleted."""
    result = await session.execute(
        delete(RangeMeasurementRow).where(RangeMeasurementRow.t_us < before_us)
    )
    return int(getattr(result, "rowcount", 0) or 0)


# --------------------------------------------------------------------------- checkpoints


def checkpoint_upsert(session: AsyncSession, values: Sequence[Mapping[str, Any]]) -> Any:
    """An INSERT ... ON CONFLICT (node_id) DO UPDATE for the session's backend."""
    dialect = session.get_bind().dialect.name
    insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
    stmt = insert(EngineCheckpointRow).values(list(values))
    columns = ("state", "state_version", "revolution", "t_us", "calibration_id", "owner")
    return stmt.on_conflict_do_update(
        index_elements=[EngineCheckpointRow.node_id],
        set_={c: stmt.excluded[c] for c in (*columns, "saved_at")},
    )


async def save_checkpoint(
    session: AsyncSession,
    node_id: int,
    state: Mapping[str, Any],
    *,
    revolution: int,
    t_us: int,
    owner: str,
    calibration_id: int | None = None,
) -> None:
    """Store a node's engine state (``PositioningEngine.to_state``), replacing the last one."""
    await session.execute(
        checkpoint_upsert(
            session,
            [
                {
                    "node_id": node_id,
                    "state": dict(state),
                    "state_version": int(state.get("version", 0)),
                    "revolution": revolution,
                    "t_us": t_us,
                    "calibration_id": calibration_id,
                    "owner": owner,
                    "saved_at": utcnow(),
                }
            ],
        )
    )


async def load_checkpoint(session: AsyncSession, node_id: int) -> EngineCheckpointRow | None:
    """The node's last engine state, or None (start with an acquisition)."""
    return await session.get(EngineCheckpointRow, node_id, populate_existing=True)


async def delete_checkpoint(session: AsyncSession, node_id: int) -> None:
    await session.execute(delete(EngineCheckpointRow).where(EngineCheckpointRow.node_id == node_id))


# --------------------------------------------------------------------------- calibration runs


async def start_run(
    session: AsyncSession,
    site_id: int,
    node_id: int | None,
    *,
    point: str | None = None,
    author: str | None = None,
) -> CalibrationRunRow:
    row = CalibrationRunRow(
        site_id=site_id, node_id=node_id, current_point=point, points=[], author=author
    )
    session.add(row)
    await session.flush()
    return row


async def get_run(session: AsyncSession, run_id: int) -> CalibrationRunRow:
    row = await session.get(CalibrationRunRow, run_id)
    if row is None:
        raise NotFoundError(f"no calibration run {run_id}")
    return row


async def list_runs(session: AsyncSession, site_id: int) -> list[CalibrationRunRow]:
    rows = await session.scalars(
        select(CalibrationRunRow)
        .where(CalibrationRunRow.site_id == site_id)
        .order_by(CalibrationRunRow.id)
    )
    return list(rows)


async def run_progress(
    session: AsyncSession,
    run_id: int,
    *,
    point: str,
    scans: int,
    finished_point: bool = False,
) -> CalibrationRunRow:
    """Record ``scans`` collected at ``point``; ``finished_point`` closes that point."""
    row = await get_run(session, run_id)
    if row.status != "running":
        raise ConflictError(f"calibration run {run_id} is {row.status}")
    now = utcnow().isoformat()
    points = [dict(p) for p in row.points]
    entry = next((p for p in points if p["point"] == point and not p.get("finished_at")), None)
    if entry is None:
        entry = {"point": point, "scans": 0, "started_at": now, "finished_at": None}
        points.append(entry)
    entry["scans"] = scans
    if finished_point:
        entry["finished_at"] = now
    row.points = points  # a new list: JSON columns do not track in-place changes
    row.current_point = None if finished_point else point
    row.scans = sum(int(p["scans"]) for p in points)
    await session.flush()
    return row


async def finish_run(
    session: AsyncSession,
    run_id: int,
    *,
    status: str = "finished",
    result_calibration_id: int | None = None,
    error: str | None = None,
) -> CalibrationRunRow:
    if status not in RUN_STATUSES or status == "running":
        raise StorageError(f"a run ends finished, failed or cancelled, not {status!r}")
    row = await get_run(session, run_id)
    if row.status != "running":
        raise ConflictError(f"calibration run {run_id} is {row.status} already")
    row.status = status
    row.result_calibration_id = result_calibration_id
    row.error = error
    row.current_point = None
    row.finished_at = utcnow()
    await session.flush()
    return row


# --------------------------------------------------------------------------- run data


def _measured_between(node_id: int, start_us: int, end_us: int | None) -> list[Any]:
    conds = [
        RangeMeasurementRow.node_id == node_id,
        RangeMeasurementRow.t_us >= start_us,
        RangeMeasurementRow.range_mm.is_not(None),
    ]
    if end_us is not None:
        conds.append(RangeMeasurementRow.t_us < end_us)
    return conds


async def measurement_counts(
    session: AsyncSession, node_id: int, start_us: int, end_us: int | None = None
) -> tuple[int, dict[str, int]]:
    """What a node measured with ``start_us <= t_us < end_us`` (None: up to now): the
    revolutions with at least one range, and the ranges per reference id (a calibration
    run's progress)."""
    conds = _measured_between(node_id, start_us, end_us)
    scans = await session.scalar(
        select(func.count(func.distinct(RangeMeasurementRow.t_us))).where(*conds)
    )
    per_ref = await session.execute(
        select(RangeMeasurementRow.ref_id, func.count())
        .where(*conds)
        .group_by(RangeMeasurementRow.ref_id)
        .order_by(RangeMeasurementRow.ref_id)
    )
    return int(scans or 0), {str(ref): int(n) for ref, n in per_ref.all()}


@dataclass(frozen=True)
class ReferenceRangeStats:
    """What a node measured to one reference over a time window: ``ranges`` stored ranges,
    their mean ``mean_mm`` and standard deviation ``sd_mm`` (population; 0 for one range),
    mm, and the mean of their ``residual_mm`` (range minus the distance predicted from the
    published pose; None when no range had a fix)."""

    ref_id: str
    ranges: int
    mean_mm: float
    sd_mm: float
    mean_pose_residual_mm: float | None


async def measurement_stats(
    session: AsyncSession, node_id: int, start_us: int, end_us: int | None = None
) -> list[ReferenceRangeStats]:
    """Per reference id (sorted), the ranges a node measured with ``start_us <= t_us <
    end_us`` (None: up to now): a calibration run's live ranges. The standard deviation comes
    from the mean of the squares (SQLite has no stddev), clamped at 0 against rounding."""
    r = RangeMeasurementRow.range_mm
    rows = await session.execute(
        select(
            RangeMeasurementRow.ref_id,
            func.count(),
            func.avg(r),
            func.avg(r * r),
            func.avg(RangeMeasurementRow.residual_mm),
        )
        .where(*_measured_between(node_id, start_us, end_us))
        .group_by(RangeMeasurementRow.ref_id)
        .order_by(RangeMeasurementRow.ref_id)
    )
    out = []
    for ref, n, mean, mean_sq, resid in rows.all():
        m = float(mean)
        out.append(
            ReferenceRangeStats(
                ref_id=str(ref),
                ranges=int(n),
                mean_mm=m,
                sd_mm=math.sqrt(max(float(mean_sq) - m * m, 0.0)),
                mean_pose_residual_mm=None if resid is None else float(resid),
            )
        )
    return out


async def measurements_between(
    session: AsyncSession, node_id: int, start_us: int, end_us: int
) -> list[RangeMeasurementRow]:
    """A node's measured ranges with ``start_us <= t_us < end_us``, in time order."""
    rows = await session.scalars(
        select(RangeMeasurementRow)
        .where(*_measured_between(node_id, start_us, end_us))
        .order_by(RangeMeasurementRow.t_us, RangeMeasurementRow.id)
    )
    return list(rows)
