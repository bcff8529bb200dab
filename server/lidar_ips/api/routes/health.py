"""Liveness, readiness and metrics (the only endpoints without credentials)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text

from lidar_ips import __version__
from lidar_ips.api.deps import GatewayDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process is up")
async def healthz(gw: GatewayDep) -> dict[str, Any]:
    return {"status": "ok", "version": __version__, "owner": gw.owner}


@router.get(
    "/readyz",
    summary="The gateway can serve: database reachable, writer running",
    responses={503: {"description": "not ready; the body says why"}},
)
async def readyz(gw: GatewayDep) -> JSONResponse:
    problems = []
    try:
        async with gw.engine.connect() as conn:
            await conn.execute(text("SELECT 1"))
    except Exception as exc:  # any driver error means "not ready", with its words
        problems.append(f"database: {type(exc).__name__}: {exc}"[:200])
    if gw.writer.stats.last_error and gw.writer.stats.batch_errors:
        problems.append(f"writer: {gw.writer.stats.last_error}"[:200])
    body = {
        "status": "ok" if not problems else "unavailable",
        "problems": problems,
        "nodes_connected": len(gw.node_sockets),
    }
    return JSONResponse(body, 200 if not problems else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(gw: GatewayDep) -> Response:
    gw.refresh_gauges()
    return Response(generate_latest(gw.metrics.registry), media_type=CONTENT_TYPE_LATEST)
