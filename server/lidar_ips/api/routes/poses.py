"""Poses (viewer): the latest of every node, a node's history a page at a time, and exports.

Time bounds in queries are ISO 8601 (``start``, ``end``: ``2026-12-20T10:00:00Z``, UTC when
no offset is given) or integer µs since the Unix epoch (``start_us``, ``end_us``); ranges
are ``start <= t < end`` (both forms given: the narrower bound holds). History pages use a
keyset cursor (``next_cursor``: stable while new poses arrive). ``every_us`` decimates: the
first pose of every ``every_us`` bucket of time. Exports stream, a page at a time from the
database, so any range can be exported without the gateway holding it in memory.
"""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import StreamingResponse

from lidar_ips.api import schemas as s
from lidar_ips.api import services
from lidar_ips.api.deps import DbDep, GatewayDep, Viewer
from lidar_ips.storage import repository as repo

router = APIRouter(tags=["poses"])

TimeParam = Annotated[
    datetime | None, Query(description="ISO 8601 date-time (UTC when it has no offset).")
]
MicrosParam = Annotated[
    int | None,
    Query(ge=-(2**62), le=2**62, description="The same bound as µs since the Unix epoch."),
]
Cursor = Annotated[
    str | None,
    Query(pattern=r"^-?[0-9]{1,18}\.[0-9]{1,18}$", description="A page's next_cursor."),
]
EveryParam = Annotated[
    int | None,
    Query(ge=1, le=2**53, description="Decimation: one pose per this many µs (first of each)."),
]


@router.get(
    "/poses/latest",
    response_model=list[s.PosePublic],
    summary="The latest stored pose of every node (optionally of one site)",
    responses=s.errors(401, 403, 404, 422),
)
async def latest(db: DbDep, who: Viewer, site: str | None = None) -> list[s.PosePublic]:
    return await services.latest_poses(db, site)


@router.get(
    "/nodes/{node}/poses",
    response_model=s.PosePage,
    summary="A node's pose history, oldest first, a page at a time",
    responses=s.errors(401, 403, 404, 422),
)
async def history(
    node: str,
    db: DbDep,
    *,
    who: Viewer,
    start: TimeParam = None,
    end: TimeParam = None,
    start_us: MicrosParam = None,
    end_us: MicrosParam = None,
    limit: Annotated[int, Query(ge=1, le=repo.MAX_PAGE)] = 1000,
    cursor: Cursor = None,
    every_us: EveryParam = None,
) -> s.PosePage:
    lo, hi = services.time_range(start, end, start_us, end_us)
    return await services.pose_page(
        db,
        node,
        start_us=lo,
        end_us=hi,
        limit=limit,
        cursor=cursor,
        every_us=every_us,
    )


_EXPORT_TYPES = {"csv": "text/csv; charset=utf-8", "geojson": "application/geo+json"}


@router.get(
    "/nodes/{node}/poses/export",
    response_class=StreamingResponse,
    response_model=None,
    summary="Export a node's poses as CSV or a GeoJSON FeatureCollection (site frame, mm)",
    responses={
        200: {
            "description": "The poses, streamed",
            "content": {
                "text/csv": {"schema": {"type": "string"}},
                "application/geo+json": {"schema": {"type": "object"}},
            },
        },
        **s.errors(401, 403, 404, 422),
    },
)
async def export(
    node: str,
    gw: GatewayDep,
    *,
    db: DbDep,
    who: Viewer,
    format: Literal["csv", "geojson"] = "csv",
    start: TimeParam = None,
    end: TimeParam = None,
    start_us: MicrosParam = None,
    end_us: MicrosParam = None,
    every_us: EveryParam = None,
) -> StreamingResponse:
    row = await repo.get_node(db, node)
    lo, hi = services.time_range(start, end, start_us, end_us)
    body = services.export_poses(
        gw.sessions,
        row.id,
        row.name,
        await services.site_names(db),
        format,
        start_us=lo,
        end_us=hi,
        every_us=every_us,
    )
    # Header values are latin-1: a node id may be any text, the file name is only a hint.
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", row.name)
    return StreamingResponse(
        body,
        media_type=_EXPORT_TYPES[format],
        headers={"Content-Disposition": f'attachment; filename="{stem}-poses.{format}"'},
    )
