"""Sites and their reference points (viewer reads; operator edits).

A site is created and updated from its site document (``docs/site-document.md``: JSON, or
YAML with ``Content-Type: application/yaml``), checked by the same code and limits as the
command line; a rejected document is a 422 whose message names every bad field. Reference
points are edited one at a time: every change is a new revision (source ``user``, author the
API key's name), and a ``reference_revision`` message goes out on the push socket.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response, status

from lidar_ips.api import schemas as s
from lidar_ips.api import services
from lidar_ips.api.bodies import read_body
from lidar_ips.api.deps import DbDep, GatewayDep, Operator, Viewer
from lidar_ips.core import limits
from lidar_ips.errors import SiteError
from lidar_ips.site_document import site_json_schema
from lidar_ips.storage import repository as repo

router = APIRouter(prefix="/sites", tags=["sites"])


def _inline(schema: dict[str, Any]) -> dict[str, Any]:
    """The site document's JSON Schema with its ``$defs`` substituted in place: a ``$ref``
    to ``#/$defs/...`` would resolve against the OpenAPI document, not this schema."""
    defs = schema.get("$defs", {})

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                rest = {k: walk(v) for k, v in node.items() if k != "$ref"}
                return {**walk(defs[ref.removeprefix("#/$defs/")]), **rest}
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    top = {k: v for k, v in schema.items() if k not in ("$defs", "$schema", "$id", "$comment")}
    out: dict[str, Any] = walk(top)
    return out


SITE_SCHEMA = _inline(site_json_schema())
_DOCUMENT_BODY = {
    "requestBody": {
        "required": True,
        "description": "A site document (docs/site-document.md); YAML also accepted.",
        "content": {"application/json": {"schema": SITE_SCHEMA}},
    }
}


async def _document(request: Request) -> bytes:
    # The site document's own limit, below the gateway's body limit: a 413, not a 422.
    return await read_body(request, limits.MAX_SITE_DOCUMENT_BYTES, "a site document")


@router.get(
    "",
    response_model=list[s.SitePublic],
    summary="List sites",
    responses=s.errors(401, 403),
)
async def list_sites(db: DbDep, who: Viewer) -> list[s.SitePublic]:
    return [await services.site_public(db, r) for r in await repo.list_sites(db)]


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=s.SiteImported,
    summary="Create a site from its site document",
    responses=s.errors(401, 403, 409, 413, 422),
    openapi_extra=_DOCUMENT_BODY,
)
async def create_site(request: Request, gw: GatewayDep, db: DbDep, who: Operator) -> s.SiteImported:
    site = services.parse_site_body(await _document(request), request.headers.get("content-type"))
    result, revisions = await services.import_site(db, site, author=who.name, create_only=True)
    await db.commit()
    services.publish_revisions(gw, site.name, revisions)
    return result


@router.get(
    "/{site}",
    response_model=s.SitePublic,
    summary="A site",
    responses=s.errors(401, 403, 404),
)
async def get_site(site: str, db: DbDep, who: Viewer) -> s.SitePublic:
    return await services.site_public(db, await repo.get_site(db, site))


@router.put(
    "/{site}",
    response_model=s.SiteImported,
    summary="Create or update a site from its site document (the name must match)",
    responses=s.errors(401, 403, 409, 413, 422),
    openapi_extra=_DOCUMENT_BODY,
)
async def put_site(
    site: str, request: Request, gw: GatewayDep, db: DbDep, who: Operator
) -> s.SiteImported:
    doc = services.parse_site_body(await _document(request), request.headers.get("content-type"))
    if doc.name != site:
        raise SiteError(f"name: the document is site {doc.name!r}, the URL names {site!r}")
    result, revisions = await services.import_site(db, doc, author=who.name)
    await db.commit()
    services.publish_revisions(gw, site, revisions)
    return result


@router.delete(
    "/{site}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    summary="Delete a site with its references, calibrations and runs (nodes stay, unassigned)",
    responses=s.errors(401, 403, 404),
)
async def delete_site(site: str, db: DbDep, who: Operator) -> Response:
    await repo.delete_site(db, site)
    await db.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{site}/document",
    response_model=dict[str, Any],
    summary="Export the site document (current references and nodes)",
    responses={
        200: {"content": {"application/json": {"schema": SITE_SCHEMA}}},
        **s.errors(401, 403, 404),
    },
)
async def export_site(site: str, db: DbDep, who: Viewer) -> dict[str, Any]:
    return await services.export_site(db, site)


# --------------------------------------------------------------------------- references


@router.get(
    "/{site}/references",
    response_model=list[s.ReferencePointPublic],
    summary="Current reference points, in site order",
    responses=s.errors(401, 403, 404),
)
async def list_references(site: str, db: DbDep, who: Viewer) -> list[s.ReferencePointPublic]:
    return await services.list_references(db, site)


@router.post(
    "/{site}/references",
    status_code=status.HTTP_201_CREATED,
    response_model=s.ReferencePointPublic,
    summary="Add a reference point (revision 1)",
    responses=s.errors(401, 403, 404, 409, 413, 422),
)
async def create_reference(
    site: str, body: s.ReferencePointCreate, gw: GatewayDep, db: DbDep, who: Operator
) -> s.ReferencePointPublic:
    rev = await services.create_reference(db, site, body, author=who.name)
    await db.commit()
    services.publish_revisions(gw, site, [rev])
    return services.reference_public(rev)


@router.get(
    "/{site}/references/{ref_id}",
    response_model=s.ReferencePointPublic,
    summary="A reference point (its current revision)",
    responses=s.errors(401, 403, 404),
)
async def get_reference(site: str, ref_id: str, db: DbDep, who: Viewer) -> s.ReferencePointPublic:
    return services.reference_public(await services.get_reference(db, site, ref_id))


@router.patch(
    "/{site}/references/{ref_id}",
    response_model=s.ReferencePointPublic,
    summary="Change a reference point (a new revision)",
    responses=s.errors(401, 403, 404, 409, 413, 422),
)
async def update_reference(
    site: str,
    ref_id: str,
    *,
    body: s.ReferencePointUpdate,
    gw: GatewayDep,
    db: DbDep,
    who: Operator,
) -> s.ReferencePointPublic:
    rev = await services.update_reference(db, site, ref_id, body, author=who.name)
    await db.commit()
    services.publish_revisions(gw, site, [rev])
    return services.reference_public(rev)


@router.delete(
    "/{site}/references/{ref_id}",
    response_model=s.ReferenceRevisionPublic,
    summary="Delete a reference point (a 'deleted' revision; the history stays)",
    responses=s.errors(401, 403, 404, 409),
)
async def delete_reference(
    site: str, ref_id: str, gw: GatewayDep, db: DbDep, who: Operator
) -> s.ReferenceRevisionPublic:
    rev = await services.delete_reference(db, site, ref_id, author=who.name)
    await db.commit()
    services.publish_revisions(gw, site, [rev])
    return services.revision_public(rev)


@router.get(
    "/{site}/references/{ref_id}/revisions",
    response_model=list[s.ReferenceRevisionPublic],
    summary="Every revision of a reference point, oldest first (deleted ones included)",
    responses=s.errors(401, 403, 404),
)
async def reference_revisions(
    site: str, ref_id: str, db: DbDep, who: Viewer
) -> list[s.ReferenceRevisionPublic]:
    return await services.reference_revisions(db, site, ref_id)


@router.get(
    "/{site}/revisions",
    response_model=list[s.ReferenceRevisionPublic],
    summary="Every reference revision of a site, oldest first",
    responses=s.errors(401, 403, 404),
)
async def site_revisions(site: str, db: DbDep, who: Viewer) -> list[s.ReferenceRevisionPublic]:
    return await services.reference_revisions(db, site, None)
