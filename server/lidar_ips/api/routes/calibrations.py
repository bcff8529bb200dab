"""Calibration documents and calibration runs of a site (viewer reads; operator acts).

**Documents.** An uploaded calibration document (``docs/calibration-document.md``) is
checked by the same code and limits as the command line, and against the site it is for
(``calibration_for_site``): one made for another site, or for other reference ids or
kinds, is a 409 with the reason; what to check before applying (a reference re-surveyed
since) comes back as ``warnings``. Applying puts it in force for the site: nodes pick it up
at their **next connection** (a live engine keeps the calibration its state was built
with; the response lists the connected nodes still on the previous one).

**Runs** (the web wizard's calibration): start a run for a node standing on a calibration
point, watch its progress (scans collected there, counted from the range measurements the
node's live session stores, so the node must be streaming), move it to the next point,
finish. Finishing computes the calibration (``lidar_ips.core.calibration.calibrate``, joint
or paper) from the ranges the engine measured at each point, keeps it as a document
(source ``run``) and can apply it. Too little data is a 409 and the run stays open.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, status

from lidar_ips.api import schemas as s
from lidar_ips.api import services
from lidar_ips.api.bodies import read_body
from lidar_ips.api.deps import DbDep, GatewayDep, Operator, Viewer
from lidar_ips.core import limits

router = APIRouter(prefix="/sites/{site}", tags=["calibrations"])

_CALIBRATION_BODY = {
    "requestBody": {
        "required": True,
        "description": "A calibration document (docs/calibration-document.md).",
        "content": {"application/json": {"schema": {"type": "object"}}},
    }
}


@router.post(
    "/calibrations",
    status_code=status.HTTP_201_CREATED,
    response_model=s.CalibrationUploaded,
    summary="Upload a calibration document for the site (checked against it; not applied)",
    responses=s.errors(401, 403, 404, 409, 413, 422),
    openapi_extra=_CALIBRATION_BODY,
)
async def upload(
    site: str,
    request: Request,
    db: DbDep,
    who: Operator,
    label: Annotated[str | None, Query(min_length=1, max_length=128)] = None,
) -> s.CalibrationUploaded:
    body = await read_body(request, limits.MAX_CALIBRATION_DOCUMENT_BYTES, "a calibration document")
    result = await services.upload_calibration(db, site, body, label=label, author=who.name)
    await db.commit()
    return result


@router.get(
    "/calibrations",
    response_model=list[s.CalibrationPublic],
    summary="The site's calibration documents, oldest first",
    responses=s.errors(401, 403, 404),
)
async def list_calibrations(site: str, db: DbDep, who: Viewer) -> list[s.CalibrationPublic]:
    return await services.list_calibrations(db, site)


@router.get(
    "/calibrations/{calibration_id}",
    response_model=s.CalibrationDetail,
    summary="A calibration document",
    responses=s.errors(401, 403, 404, 422),
)
async def get_calibration(
    site: str, calibration_id: int, db: DbDep, who: Viewer
) -> s.CalibrationDetail:
    return await services.get_calibration(db, site, calibration_id)


@router.post(
    "/calibrations/{calibration_id}/apply",
    response_model=s.CalibrationApplied,
    summary="Put a calibration in force (nodes use it from their next connection)",
    responses=s.errors(401, 403, 404, 409, 422),
)
async def apply(
    site: str, calibration_id: int, gw: GatewayDep, db: DbDep, who: Operator
) -> s.CalibrationApplied:
    result = await services.apply_calibration(gw, db, site, calibration_id, author=who.name)
    await db.commit()
    return result


@router.delete(
    "/calibration",
    response_model=s.CalibrationApplied,
    summary="Withdraw the calibration in force (nodes run uncalibrated from their next connection)",
    responses=s.errors(401, 403, 404),
)
async def withdraw(site: str, gw: GatewayDep, db: DbDep, who: Operator) -> s.CalibrationApplied:
    result = await services.apply_calibration(gw, db, site, None, author=who.name)
    await db.commit()
    return result


# --------------------------------------------------------------------------- runs


@router.post(
    "/calibration-runs",
    status_code=status.HTTP_201_CREATED,
    response_model=s.CalibrationRunPublic,
    summary="Start a calibration run: the node stands on a calibration point",
    responses=s.errors(401, 403, 404, 409, 413, 422),
)
async def start_run(
    site: str, body: s.CalibrationRunCreate, gw: GatewayDep, db: DbDep, who: Operator
) -> s.CalibrationRunPublic:
    run = await services.start_run(db, site, body, author=who.name)
    await db.commit()
    return await services.run_public(gw, db, run)


@router.get(
    "/calibration-runs",
    response_model=list[s.CalibrationRunPublic],
    summary="The site's calibration runs, oldest first",
    responses=s.errors(401, 403, 404),
)
async def list_runs(
    site: str, gw: GatewayDep, db: DbDep, who: Viewer
) -> list[s.CalibrationRunPublic]:
    return await services.list_runs(gw, db, site)


@router.get(
    "/calibration-runs/{run_id}",
    response_model=s.CalibrationRunPublic,
    summary="A run and its live progress (scans per point so far)",
    responses=s.errors(401, 403, 404, 422),
)
async def get_run(
    site: str, run_id: int, gw: GatewayDep, db: DbDep, who: Viewer
) -> s.CalibrationRunPublic:
    return await services.run_public(gw, db, await services.site_run(db, site, run_id))


@router.post(
    "/calibration-runs/{run_id}/point",
    response_model=s.CalibrationRunPublic,
    summary="The node now stands on another point (the current one is closed)",
    responses=s.errors(401, 403, 404, 409, 413, 422),
)
async def next_point(
    site: str,
    run_id: int,
    *,
    body: s.CalibrationRunPoint,
    gw: GatewayDep,
    db: DbDep,
    who: Operator,
) -> s.CalibrationRunPublic:
    run = await services.next_point(gw, db, site, run_id, body.point)
    await db.commit()
    return await services.run_public(gw, db, run)


@router.post(
    "/calibration-runs/{run_id}/finish",
    response_model=s.CalibrationRunPublic,
    summary="Compute the calibration from what the run collected (and optionally apply it)",
    responses=s.errors(401, 403, 404, 409, 413, 422),
)
async def finish_run(
    site: str,
    run_id: int,
    *,
    body: s.CalibrationRunFinish,
    gw: GatewayDep,
    db: DbDep,
    who: Operator,
) -> s.CalibrationRunPublic:
    run, warnings = await services.finish_run(gw, db, site, run_id, body, author=who.name)
    await db.commit()
    return await services.run_public(gw, db, run, warnings=warnings)


@router.post(
    "/calibration-runs/{run_id}/cancel",
    response_model=s.CalibrationRunPublic,
    summary="Cancel a run (what it collected stays in the measurements)",
    responses=s.errors(401, 403, 404, 409, 422),
)
async def cancel_run(
    site: str, run_id: int, gw: GatewayDep, db: DbDep, who: Operator
) -> s.CalibrationRunPublic:
    run = await services.cancel_run(gw, db, site, run_id)
    await db.commit()
    return await services.run_public(gw, db, run)


@router.post(
    "/calibration-runs/{run_id}/apply",
    response_model=s.CalibrationApplied,
    summary="Put the run's resulting calibration in force",
    responses=s.errors(401, 403, 404, 409, 422),
)
async def apply_run(
    site: str, run_id: int, gw: GatewayDep, db: DbDep, who: Operator
) -> s.CalibrationApplied:
    result = await services.apply_run(gw, db, site, run_id, author=who.name)
    await db.commit()
    return result
