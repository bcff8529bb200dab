"""API keys (admin): create (the secret is shown once), list, revoke."""

from __future__ import annotations

from fastapi import APIRouter, status

from lidar_ips.api import schemas as s
from lidar_ips.api import services
from lidar_ips.api.deps import Admin, DbDep
from lidar_ips.credentials import new_api_key
from lidar_ips.storage import repository as repo

router = APIRouter(prefix="/keys", tags=["keys"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=s.ApiKeyCreated,
    summary="Create an API key (its secret is in this response only)",
    responses=s.errors(401, 403, 413, 422),
)
async def create_key(body: s.ApiKeyCreate, db: DbDep, who: Admin) -> s.ApiKeyCreated:
    key = new_api_key()
    row = await repo.create_api_key(
        db, name=body.name, prefix=key.key_id, key_hash=key.digest, role=body.role,
        created_by=who.name,
    )  # fmt: skip
    await db.commit()
    return s.ApiKeyCreated(**services.key_public(row).model_dump(), secret=key.secret)


@router.get(
    "",
    response_model=list[s.ApiKeyPublic],
    summary="List API keys (never their secrets)",
    responses=s.errors(401, 403),
)
async def list_keys(db: DbDep, who: Admin) -> list[s.ApiKeyPublic]:
    return [services.key_public(r) for r in await repo.list_api_keys(db)]


@router.delete(
    "/{key_id}",
    response_model=s.ApiKeyPublic,
    summary="Revoke an API key (at once, tickets included; idempotent)",
    responses=s.errors(401, 403, 404, 422),
)
async def revoke_key(key_id: str, db: DbDep, who: Admin) -> s.ApiKeyPublic:
    row = await repo.revoke_api_key(db, key_id)
    await db.commit()
    return services.key_public(row)
