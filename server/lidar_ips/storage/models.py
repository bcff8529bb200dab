"""The gateway's tables (SQLAlchemy 2, typed declarative; one Alembic migration per change).

Units and frames follow the core: millimetres and degrees in the site's room frame. Times:
the low-rate tables use :class:`UtcDateTime` (timezone-aware UTC datetimes on both
backends); the two high-rate tables (``poses``, ``range_measurements``) store
``t_us``, integer microseconds since the Unix epoch in UTC (gateway time), because integers
are cheap to insert, sort and bucket (decimation) identically on SQLite and PostgreSQL.

Nothing here is process-local: every identity is a database key or a unique natural key
(site name, node name, key prefix), revisions are append-only rows, and "which calibration
is in force" is the latest row of ``calibration_applications``, so several gateway
processes can share one PostgreSQL.

Not-a-number never reaches a column: an acquiring pose has no position, stored as NULL
(SQLite cannot store NaN; PostgreSQL could, but the two must read the same).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING_CONVENTION = {
    # Named constraints, so migrations can drop and alter them on every backend.
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

NAME_LENGTH = 64
"""Longest site, node and reference id (the site document's ids are shorter)."""

# SQLite autoincrements only an INTEGER PRIMARY KEY; PostgreSQL gets 64-bit ids for the
# high-rate tables (500 nodes at 6 Hz fill 2**31 pose ids in 8 days of measurements).
BigId = BigInteger().with_variant(Integer(), "sqlite")


class UtcDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend (SQLite stores it naive, in UTC)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime: give an aware one (datetime.now(UTC))")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        datetime: UtcDateTime(),
        dict[str, Any]: JSON(),
        list[Any]: JSON(),
    }


class SiteRow(Base):
    """A surveyed room; its reference points are in ``reference_revisions``."""

    __tablename__ = "sites"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH), unique=True)
    outline: Mapped[list[Any] | None] = mapped_column(JSON)
    """[[x, y], ...] mm, room frame, or NULL."""
    calibration_points: Mapped[list[Any]] = mapped_column(JSON)
    """[{"id": "N", "x": ..., "y": ...}, ...] mm, room frame."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


REVISION_SOURCES = ("document", "user", "rpum", "calibration")
"""Who made a reference revision: a site document import, a person over the API, the online
reference update (RPUM) or an applied calibration."""


class ReferenceRevision(Base):
    """One version of one reference point: every change is a new row, never an update.

    The point's current state is its highest ``revision``; ``deleted`` marks a revision that
    removed it. ``position`` is the point's place in the site (the engine's reference
    index), fixed when the point is created.
    """

    __tablename__ = "reference_revisions"
    __table_args__ = (
        UniqueConstraint("site_id", "ref_id", "revision"),
        Index(None, "site_id", "created_at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    ref_id: Mapped[str] = mapped_column(String(NAME_LENGTH))
    revision: Mapped[int]
    position: Mapped[int]
    kind: Mapped[str] = mapped_column(String(8))
    """plate or pole."""
    x_mm: Mapped[float] = mapped_column(Float)
    y_mm: Mapped[float] = mapped_column(Float)
    facing_deg: Mapped[float | None] = mapped_column(Float)
    width_mm: Mapped[float | None] = mapped_column(Float)
    radius_mm: Mapped[float | None] = mapped_column(Float)
    deleted: Mapped[bool] = mapped_column(Boolean, default=False)
    source: Mapped[str] = mapped_column(String(16))
    """One of :data:`REVISION_SOURCES`."""
    author: Mapped[str | None] = mapped_column(String(128))
    note: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class CalibrationDocumentRow(Base):
    """A calibration document (``docs/calibration-document.md``) kept for a site."""

    __tablename__ = "calibration_documents"
    __table_args__ = (Index(None, "site_id", "created_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    label: Mapped[str] = mapped_column(String(128))
    method: Mapped[str] = mapped_column(String(16))
    """joint or paper (the document's own ``method``)."""
    document: Mapped[dict[str, Any]] = mapped_column(JSON)
    sha256: Mapped[str] = mapped_column(String(64))
    """Of the canonical JSON text: the same document uploaded twice is recognisable."""
    source: Mapped[str] = mapped_column(String(16))
    """upload or run."""
    author: Mapped[str | None] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class CalibrationApplication(Base):
    """A decision about which calibration is in force at a site (the latest row wins).

    ``calibration_id`` NULL withdraws the calibration (the site runs uncalibrated).
    """

    __tablename__ = "calibration_applications"
    __table_args__ = (Index(None, "site_id", "id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    calibration_id: Mapped[int | None] = mapped_column(
        ForeignKey("calibration_documents.id", ondelete="CASCADE")
    )
    author: Mapped[str | None] = mapped_column(String(128))
    applied_at: Mapped[datetime] = mapped_column(default=utcnow)


NODE_STATUSES = ("registered", "online", "offline", "disabled")


class NodeRow(Base):
    """A node (an X2 on an ESP32, or on a laptop or Pi running ``node stream``)."""

    __tablename__ = "nodes"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH), unique=True)
    site_id: Mapped[int | None] = mapped_column(ForeignKey("sites.id", ondelete="SET NULL"))
    token_hash: Mapped[str | None] = mapped_column(String(128))
    """Hash of the node's stream token; NULL for a node known from a site document only,
    which cannot connect until it is registered."""
    token_created_at: Mapped[datetime | None]
    heading_deg: Mapped[float | None] = mapped_column(Float)
    """Room bearing of the X2's 0-degree mark when mounted fixed; NULL when free."""
    initial_x_mm: Mapped[float | None] = mapped_column(Float)
    initial_y_mm: Mapped[float | None] = mapped_column(Float)
    status: Mapped[str] = mapped_column(String(16), default="registered")
    """One of :data:`NODE_STATUSES`."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[datetime | None]


class NodeSessionRow(Base):
    """One stream connection of a node: when, from where, to which gateway, what arrived."""

    __tablename__ = "node_sessions"
    __table_args__ = (Index(None, "node_id", "connected_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    node_id: Mapped[int] = mapped_column(ForeignKey("nodes.id", ondelete="CASCADE"))
    gateway: Mapped[str] = mapped_column(String(128))
    """The gateway process that served it (host:pid): sessions of several processes."""
    remote: Mapped[str | None] = mapped_column(String(128))
    protocol: Mapped[str | None] = mapped_column(String(16))
    firmware: Mapped[str | None] = mapped_column(String(64))
    connected_at: Mapped[datetime] = mapped_column(default=utcnow)
    disconnected_at: Mapped[datetime | None]
    close_code: Mapped[int | None]
    close_reason: Mapped[str | None] = mapped_column(String(256))
    frames: Mapped[int] = mapped_column(BigInteger, default=0)
    duplicate_frames: Mapped[int] = mapped_column(BigInteger, default=0)
    missing_frames: Mapped[int] = mapped_column(BigInteger, default=0)
    bad_frames: Mapped[int] = mapped_column(BigInteger, default=0)
    packets: Mapped[int] = mapped_column(BigInteger, default=0)
    checksum_errors: Mapped[int] = mapped_column(BigInteger, default=0)
    bytes: Mapped[int] = mapped_column(BigInteger, default=0)
    revolutions: Mapped[int] = mapped_column(BigInteger, default=0)


API_ROLES = ("viewer", "operator", "admin")


class ApiKeyRow(Base):
    """An API key, stored hashed; ``prefix`` is its public, non-secret handle."""

    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    prefix: Mapped[str] = mapped_column(String(32), unique=True)
    key_hash: Mapped[str] = mapped_column(String(128))
    role: Mapped[str] = mapped_column(String(16))
    """One of :data:`API_ROLES`."""
    created_by: Mapped[str | None] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[datetime | None]
    revoked_at: Mapped[datetime | None]


class PoseRow(Base):
    """One published pose per revolution (``lidar_ips.core.poses.PoseRecord``).

    ``t_us``: gateway time, µs since the epoch (UTC); ``node_t_s`` the node clock's.
    Position NULL while acquiring. ``cov_*``: the 2 x 2 position covariance, mm².
    ``refs_used``: reference ids fused. The index (node_id, t_us, id) serves both the latest
    pose of a node (a backward scan of one entry) and its history by time range with keyset
    pagination.
    """

    __tablename__ = "poses"
    __table_args__ = (Index(None, "node_id", "t_us", "id"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    node_id: Mapped[int] = mapped_column(ForeignKey("nodes.id", ondelete="CASCADE"))
    site_id: Mapped[int | None] = mapped_column(ForeignKey("sites.id", ondelete="SET NULL"))
    t_us: Mapped[int] = mapped_column(BigInteger)
    node_t_s: Mapped[float | None] = mapped_column(Float)
    revolution: Mapped[int]
    x_mm: Mapped[float | None] = mapped_column(Float)
    y_mm: Mapped[float | None] = mapped_column(Float)
    heading_deg: Mapped[float | None] = mapped_column(Float)
    sigma_mm: Mapped[float | None] = mapped_column(Float)
    cov_xx: Mapped[float | None] = mapped_column(Float)
    cov_xy: Mapped[float | None] = mapped_column(Float)
    cov_yy: Mapped[float | None] = mapped_column(Float)
    residual_rms_mm: Mapped[float | None] = mapped_column(Float)
    refs_used: Mapped[list[Any]] = mapped_column(JSON)
    quality: Mapped[str] = mapped_column(String(16))
    """ok, degraded, coasting, acquiring or reinit (``lidar_ips.core.poses.Quality``)."""


class RangeMeasurementRow(Base):
    """What one revolution measured to one reference (kept ``raw_retention_days``).

    Belongs to the pose of the same ``(node_id, t_us)`` (no foreign key: measurements are
    shed first under load and purged by age, poses are kept). ``range_mm``: raw range from
    the X2's axis to the reference point; ``x2_angle_deg``: its measured X2 angle (sensor
    frame, clockwise); ``residual_mm``: range minus the distance predicted from the
    published pose (NULL without a fix); ``used`` whether it was fused, else ``reason``
    (``lidar_ips.core.observations.RejectReason``) and ``detail``.
    """

    __tablename__ = "range_measurements"
    __table_args__ = (Index(None, "node_id", "t_us"), Index(None, "t_us"))

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    node_id: Mapped[int] = mapped_column(ForeignKey("nodes.id", ondelete="CASCADE"))
    t_us: Mapped[int] = mapped_column(BigInteger)
    ref_id: Mapped[str] = mapped_column(String(NAME_LENGTH))
    used: Mapped[bool] = mapped_column(Boolean)
    reason: Mapped[str | None] = mapped_column(String(24))
    detail: Mapped[str | None] = mapped_column(String(256))
    range_mm: Mapped[float | None] = mapped_column(Float)
    x2_angle_deg: Mapped[float | None] = mapped_column(Float)
    sigma_mm: Mapped[float | None] = mapped_column(Float)
    residual_mm: Mapped[float | None] = mapped_column(Float)
    n_samples: Mapped[int | None]


class EngineCheckpointRow(Base):
    """The latest engine state of a node (``PositioningEngine.to_state``), one row per node.

    ``calibration_id``: the calibration the engine ran with (a state is only valid with
    it); ``owner``: the gateway process that wrote it.
    """

    __tablename__ = "engine_checkpoints"

    node_id: Mapped[int] = mapped_column(
        ForeignKey("nodes.id", ondelete="CASCADE"), primary_key=True
    )
    state: Mapped[dict[str, Any]] = mapped_column(JSON)
    state_version: Mapped[int]
    revolution: Mapped[int]
    t_us: Mapped[int] = mapped_column(BigInteger)
    calibration_id: Mapped[int | None] = mapped_column(
        ForeignKey("calibration_documents.id", ondelete="SET NULL")
    )
    owner: Mapped[str] = mapped_column(String(128))
    saved_at: Mapped[datetime] = mapped_column(default=utcnow)


RUN_STATUSES = ("running", "finished", "failed", "cancelled")


class CalibrationRunRow(Base):
    """A calibration run: a node stands at calibration points in turn, scans are collected.

    ``points``: [{"point": "N", "scans": 120, "started_at": ISO, "finished_at": ISO}, ...];
    ``current_point`` the one being captured; ``result_calibration_id`` the document it
    produced.
    """

    __tablename__ = "calibration_runs"
    __table_args__ = (Index(None, "site_id", "started_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"))
    node_id: Mapped[int | None] = mapped_column(ForeignKey("nodes.id", ondelete="SET NULL"))
    status: Mapped[str] = mapped_column(String(16), default="running")
    """One of :data:`RUN_STATUSES`."""
    current_point: Mapped[str | None] = mapped_column(String(NAME_LENGTH))
    scans: Mapped[int] = mapped_column(default=0)
    points: Mapped[list[Any]] = mapped_column(JSON)
    result_calibration_id: Mapped[int | None] = mapped_column(
        ForeignKey("calibration_documents.id", ondelete="SET NULL")
    )
    error: Mapped[str | None] = mapped_column(Text)
    author: Mapped[str | None] = mapped_column(String(128))
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[datetime | None]
