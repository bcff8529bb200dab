"""Request and response models of the REST resources (``/api/v1``).

One family per entity: ``...Create`` (a POST body), ``...Update`` (a PATCH body: every field
optional, omitted means unchanged), ``...Public`` (what a response shows; ORM rows are never
returned directly). Every model forbids unknown fields, and request models are strict: a
JSON string or boolean is never coerced into a number (``"12"`` or ``true`` for ``x_mm`` is a
422), nor a number into a string.

Units and frames follow the core: millimetres and degrees in the site's room frame (x right,
y up, bearings counter-clockwise from +x); times are ISO 8601 UTC, and pose times also as
integer microseconds since the Unix epoch (``t_us``, gateway time).
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from lidar_ips.core import limits
from lidar_ips.storage.models import NAME_LENGTH

PathId = Annotated[
    str,
    Field(
        min_length=1,
        max_length=NAME_LENGTH,
        pattern=r"^[^\s/]([^/]*[^\s/])?$",
        description=f"1-{NAME_LENGTH} characters, no '/', no surrounding whitespace.",
    ),
]
"""A site, node or reference id as the API accepts it: it must fit the database column and
be usable as one URL path segment."""

Coordinate = Annotated[
    float,
    Field(ge=-limits.MAX_COORDINATE_MM, le=limits.MAX_COORDINATE_MM, description="mm, room frame."),
]
Angle = Annotated[
    float,
    Field(
        ge=-limits.MAX_ANGLE_DEG,
        le=limits.MAX_ANGLE_DEG,
        description="Degrees counter-clockwise from +x (room frame), kept as given.",
    ),
]
PlateWidth = Annotated[float, Field(ge=limits.MIN_PLATE_WIDTH_MM, le=limits.MAX_PLATE_WIDTH_MM)]
PoleRadius = Annotated[float, Field(ge=limits.MIN_POLE_RADIUS_MM, le=limits.MAX_POLE_RADIUS_MM)]
Note = Annotated[str, Field(max_length=1000, description="Why the change was made.")]
Label = Annotated[str, Field(min_length=1, max_length=128)]


class _In(BaseModel):
    """A request body: unknown fields refused, no coercion, finite numbers only."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class _Out(BaseModel):
    """A response body (closed: clients may rely on the fields listed)."""

    model_config = ConfigDict(extra="forbid")


# --------------------------------------------------------------------------- errors


class FieldProblem(_Out):
    loc: list[str]
    msg: str


class ErrorDetail(_Out):
    status: int = Field(description="The HTTP status, repeated.")
    type: str = Field(description="unauthorized, forbidden, not_found, conflict, invalid, ...")
    message: str = Field(description="One line (or one line per problem) for a person.")
    detail: list[FieldProblem] | None = Field(
        default=None, description="Request validation only: one entry per field problem."
    )


class ErrorBody(_Out):
    """Every error response: ``{"error": {"status", "type", "message"[, "detail"]}}``."""

    error: ErrorDetail


def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` for a route: the error statuses it can return, with the error body."""
    text = {
        401: "Missing or invalid API key",
        403: "The key's role is too low",
        404: "No such resource",
        409: "Conflicts with the current state",
        413: "Request body over the limit",
        422: "The request or document is invalid (the message names the field)",
        503: "Database unavailable",
    }
    return {s: {"model": ErrorBody, "description": text.get(s, "Error")} for s in statuses}


# --------------------------------------------------------------------------- API keys

RoleName = Literal["viewer", "operator", "admin"]


class ApiKeyCreate(_In):
    name: Annotated[str, Field(min_length=1, max_length=128, description="Who or what uses it.")]
    role: RoleName


class ApiKeyPublic(_Out):
    id: str = Field(description="The key's public id (the 8 characters after lips_key_).")
    name: str
    role: RoleName
    created_by: str | None
    created_at: datetime
    last_used_at: datetime | None
    revoked_at: datetime | None


class WhoAmI(_Out):
    """The key a request was made with (``GET /me``)."""

    key_id: str = Field(description="The key's public id.")
    name: str
    role: RoleName


class ApiKeyCreated(ApiKeyPublic):
    secret: str = Field(description="The key itself: shown this once, stored only hashed.")


# --------------------------------------------------------------------------- sites


class CalibrationPointPublic(_Out):
    id: str
    x_mm: float
    y_mm: float


class SitePublic(_Out):
    name: str
    outline: list[list[float]] | None = Field(description="[[x, y], ...] mm, or null.")
    calibration_points: list[CalibrationPointPublic]
    references: int = Field(description="Number of current reference points.")
    nodes: list[str] = Field(description="Nodes assigned to the site.")
    calibration_in_force: int | None = Field(description="Id of the calibration in force.")
    created_at: datetime
    updated_at: datetime


class SiteImported(_Out):
    site: SitePublic
    created: bool = Field(description="Whether the site was new.")
    revisions: int = Field(description="Reference revisions the import made.")


# --------------------------------------------------------------------------- references

ReferenceKind = Literal["plate", "pole"]


class ReferencePointCreate(_In):
    """A new reference point; plates need ``facing_deg``, poles ``radius_mm``."""

    id: PathId
    kind: ReferenceKind
    x_mm: Coordinate
    y_mm: Coordinate
    facing_deg: Angle | None = None
    width_mm: PlateWidth | None = None
    radius_mm: PoleRadius | None = None
    note: Note | None = None


class ReferencePointUpdate(_In):
    """A change to a reference point: omitted fields keep their value; null clears an
    optional one (``width_mm``). Changing ``kind`` needs the new kind's fields."""

    kind: ReferenceKind | None = None
    x_mm: Coordinate | None = None
    y_mm: Coordinate | None = None
    facing_deg: Angle | None = None
    width_mm: PlateWidth | None = None
    radius_mm: PoleRadius | None = None
    note: Note | None = None


class ReferencePointPublic(_Out):
    id: str
    kind: ReferenceKind
    x_mm: float
    y_mm: float
    facing_deg: float | None
    width_mm: float | None
    radius_mm: float | None
    revision: int = Field(description="The current revision number (1 = as created).")
    source: str = Field(description="Who made it: document, user, rpum or calibration.")
    author: str | None
    updated_at: datetime


class ReferenceRevisionPublic(_Out):
    id: str
    revision: int
    deleted: bool
    kind: ReferenceKind
    x_mm: float
    y_mm: float
    facing_deg: float | None
    width_mm: float | None
    radius_mm: float | None
    source: str
    author: str | None
    note: str | None
    created_at: datetime


# --------------------------------------------------------------------------- calibrations


class CalibrationPublic(_Out):
    id: int
    site: str
    label: str
    method: str = Field(description="joint or paper.")
    sha256: str = Field(description="Of the canonical JSON: equal documents, equal hashes.")
    source: str = Field(description="upload or run.")
    author: str | None
    created_at: datetime
    in_force: bool


class CalibrationDetail(CalibrationPublic):
    document: dict[str, Any] = Field(description="The calibration document.")


class CalibrationUploaded(_Out):
    calibration: CalibrationPublic
    warnings: list[str] = Field(description="What to check before applying it.")


class CalibrationApplied(_Out):
    site: str
    calibration_id: int | None = Field(description="Now in force; null: none (uncalibrated).")
    applied_at: datetime
    warnings: list[str]
    pending_nodes: list[str] = Field(
        description="Connected nodes still on the previous calibration until they reconnect."
    )


# --------------------------------------------------------------------------- runs

RunStatus = Literal["running", "finished", "failed", "cancelled"]


class CalibrationRunCreate(_In):
    node: PathId = Field(description="The node standing on the point (assigned to the site).")
    point: PathId = Field(description="The calibration point it stands on now.")


class CalibrationRunPoint(_In):
    point: PathId = Field(description="The calibration point the node stands on now.")


class CalibrationRunFinish(_In):
    method: Literal["joint", "paper"] = "joint"
    label: Label | None = Field(default=None, description="Default: 'run <id>'.")
    apply: bool = Field(default=False, description="Put the result in force at once.")


class RunReferencePublic(_Out):
    """What the node measured to one reference at one point of a run, so far."""

    ref: str
    ranges: int = Field(description="Ranges collected.")
    range_mm: float = Field(description="Their mean, mm.")
    range_sd_mm: float = Field(description="Their standard deviation, mm (the range noise).")
    expected_mm: float | None = Field(
        description="Distance from the calibration point to the reference as the site has "
        "it now, mm (None: the reference is no longer in the site)."
    )
    residual_mm: float | None = Field(
        description="range_mm - expected_mm: the bias the calibration will correct there "
        "(the paper's EC offset), mm."
    )
    pose_residual_mm: float | None = Field(
        description="Mean of the ranges minus the distance from the node's published pose, "
        "mm (None without a fix)."
    )


class RunPointPublic(_Out):
    point: str
    started_at: datetime
    finished_at: datetime | None
    scans: int = Field(description="Revolutions with at least one reference range.")
    observations: dict[str, int] = Field(description="Ranges collected, per reference id.")
    references: list[RunReferencePublic] = Field(
        default_factory=list,
        description="Per reference id (sorted): ranges and residuals so far (empty for a "
        "point of a cancelled run that was never closed).",
    )


class CalibrationRunPublic(_Out):
    id: int
    site: str
    node: str | None
    status: RunStatus
    current_point: str | None
    scans: int = Field(description="Revolutions collected over all points.")
    points: list[RunPointPublic]
    node_connected: bool
    result_calibration_id: int | None
    error: str | None
    warnings: list[str] = Field(default_factory=list, description="Of the computed result.")
    author: str | None
    started_at: datetime
    finished_at: datetime | None


# --------------------------------------------------------------------------- nodes

NodeStatus = Literal["registered", "online", "offline", "disabled"]


class NodeCreate(_In):
    id: PathId
    site: PathId | None = None
    heading_deg: Angle | None = Field(
        default=None, description="Room bearing of the X2's 0-degree mark when mounted fixed."
    )


class NodeUpdate(_In):
    """Omitted fields keep their value; ``site``/``heading_deg`` null clears them. A connected
    node runs with the change from its next connection."""

    site: PathId | None = None
    heading_deg: Angle | None = None


class PosePublic(_Out):
    node: str
    site: str | None
    t: datetime = Field(description="Gateway time, UTC.")
    t_us: int = Field(description="Gateway time, µs since the Unix epoch.")
    revolution: int
    x_mm: float | None = Field(description="Null while acquiring (no fix).")
    y_mm: float | None
    heading_deg: float | None
    sigma_mm: float | None
    cov_mm2: list[float | None] | None = Field(description="[xx, xy, yy] mm², or null.")
    refs_used: list[str]
    residual_rms_mm: float | None = Field(
        default=None,
        description="RMS of the fused ranges' residuals (innovations), mm; null without a fix.",
    )
    quality: str = Field(description="ok, degraded, coasting, acquiring or reinit.")


class NodeLive(_Out):
    """Counters of the node's live session on this gateway process (since it opened)."""

    connected: bool
    frames: int
    duplicates: int
    frames_lost: int
    bad_frames: int
    poses: int
    firmware: str | None = None
    rssi_dbm: int | None = None
    uptime_s: float | None = None
    free_heap_bytes: int | None = None
    uart_overruns: int | None = None
    scan_hz: float | None = None


class NodePublic(_Out):
    id: str
    site: str | None
    heading_deg: float | None
    status: NodeStatus
    has_token: bool = Field(description="False for a node known from a site document only.")
    token_created_at: datetime | None
    created_at: datetime
    last_seen_at: datetime | None


class NodeDetail(NodePublic):
    live: NodeLive | None = Field(description="Null when no session of it lives here.")
    last_pose: PosePublic | None


class NodeRegistered(_Out):
    node: NodePublic
    token: str = Field(description="The node's stream token: shown this once.")


# --------------------------------------------------------------------------- poses


class PosePage(_Out):
    poses: list[PosePublic]
    next_cursor: str | None = Field(description="Pass as ?cursor= for the next page.")
