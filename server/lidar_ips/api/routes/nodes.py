"""Nodes (viewer reads; admin registers, rotates, changes and deletes).

The token of a registered or rotated node is in that response only (stored hashed). A
change of site or heading, like a new calibration, reaches a connected node at its next
connection; rotating the token or deleting the node closes its live stream at once (close
code 1000), so it reconnects and meets the new credentials.
"""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from lidar_ips.api import schemas as s
from lidar_ips.api import services
from lidar_ips.api.deps import Admin, DbDep, GatewayDep, Viewer
from lidar_ips.credentials import new_node_token
from lidar_ips.storage import repository as repo

router = APIRouter(prefix="/nodes", tags=["nodes"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=s.NodeRegistered,
    summary="Register a node (its stream token is in this response only)",
    responses=s.errors(401, 403, 404, 409, 413, 422),
)
async def register_node(body: s.NodeCreate, db: DbDep, who: Admin) -> s.NodeRegistered:
    token = new_node_token()
    row = await services.register_node(db, body, token.digest)
    await db.commit()
    sites = await services.site_names(db)
    return s.NodeRegistered(node=services.node_public(row, sites), token=token.secret)


@router.get(
    "",
    response_model=list[s.NodePublic],
    summary="List nodes (optionally of one site)",
    responses=s.errors(401, 403, 404, 422),
)
async def list_nodes(db: DbDep, who: Viewer, site: str | None = None) -> list[s.NodePublic]:
    site_id = None if site is None else (await repo.get_site(db, site)).id
    sites = await services.site_names(db)
    return [services.node_public(r, sites) for r in await repo.list_nodes(db, site_id)]


@router.get(
    "/{node}",
    response_model=s.NodeDetail,
    summary="A node: status, last seen, live counters when connected, last pose",
    responses=s.errors(401, 403, 404),
)
async def get_node(node: str, gw: GatewayDep, db: DbDep, who: Viewer) -> s.NodeDetail:
    return await services.node_detail(gw, db, node)


@router.patch(
    "/{node}",
    response_model=s.NodePublic,
    summary="Change a node's site or heading (a connected node: from its next connection)",
    responses=s.errors(401, 403, 404, 413, 422),
)
async def update_node(node: str, body: s.NodeUpdate, db: DbDep, who: Admin) -> s.NodePublic:
    row = await services.update_node(db, node, body)
    await db.commit()
    return services.node_public(row, await services.site_names(db))


@router.post(
    "/{node}/token",
    response_model=s.NodeRegistered,
    summary="Rotate a node's token (the new one is in this response only; the old stops now)",
    responses=s.errors(401, 403, 404),
)
async def rotate_token(node: str, gw: GatewayDep, db: DbDep, who: Admin) -> s.NodeRegistered:
    token = new_node_token()
    row = await repo.rotate_node_token(db, node, token.digest)
    await db.commit()
    await services.close_node_socket(gw, node, "token rotated")
    sites = await services.site_names(db)
    return s.NodeRegistered(node=services.node_public(row, sites), token=token.secret)


@router.delete(
    "/{node}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    summary="Delete a node with its poses and sessions (its stream is closed)",
    responses=s.errors(401, 403, 404),
)
async def delete_node(node: str, gw: GatewayDep, db: DbDep, who: Admin) -> Response:
    await repo.delete_node(db, node)
    await db.commit()
    await services.close_node_socket(gw, node, "node deleted")
    return Response(status_code=status.HTTP_204_NO_CONTENT)
