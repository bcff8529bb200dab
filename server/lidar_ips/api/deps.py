"""Typed dependencies of the routers: the gateway, a database session, the caller's key."""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.ext.asyncio import AsyncSession

from lidar_ips.api.errors import ForbiddenError
from lidar_ips.api.gateway import Gateway
from lidar_ips.credentials import AuthError, Role, bearer, matches, parse_secret
from lidar_ips.storage import repository as repo
from lidar_ips.storage.database import reading


def gateway_of(request: Request) -> Gateway:
    gw: Gateway = request.app.state.gateway
    return gw


GatewayDep = Annotated[Gateway, Depends(gateway_of)]


async def db_session(request: Request, gw: GatewayDep) -> AsyncIterator[AsyncSession]:
    """A session per request; the route commits what it changes (``await db.commit()``).
    A request that cannot change anything (GET, HEAD) declares it, so that on SQLite it never
    holds the write lock; the others take it at once (a read-then-write cannot then fail on
    a concurrent commit)."""
    async with gw.sessions() as session:
        if request.method in ("GET", "HEAD", "OPTIONS"):
            await reading(session)
        yield session


DbDep = Annotated[AsyncSession, Depends(db_session)]


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's public id, its name and role."""

    key_id: str
    name: str
    role: Role


async def authenticate(db: AsyncSession, secret: str) -> Principal:
    """The key behind ``secret``; AuthError (401) for anything but a live, matching key."""
    key_id = parse_secret(secret, "key")
    row = await repo.find_api_key(db, key_id)
    # The same message whether the id is unknown, the key revoked or the secret wrong.
    if row is None or row.revoked_at is not None or not matches(secret, row.key_hash):
        raise AuthError("invalid API key")
    return Principal(key_id=row.prefix, name=row.name, role=Role.parse(row.role))


async def principal_for_key_id(db: AsyncSession, key_id: str) -> Principal:
    """The key a ticket names, if it is still live (a revoked key's tickets fail here)."""
    row = await repo.find_api_key(db, key_id)
    if row is None or row.revoked_at is not None:
        raise AuthError("invalid ticket")
    return Principal(key_id=row.prefix, name=row.name, role=Role.parse(row.role))


def require(role: Role) -> Callable[[Request, AsyncSession], Awaitable[Principal]]:
    """A dependency: the caller's key, which must have at least ``role``."""

    async def dependency(request: Request, db: DbDep) -> Principal:
        who = await authenticate(db, bearer(request.headers.get("authorization")))
        if who.role < role:
            raise ForbiddenError(
                f"this needs the {role.name} role; key {who.key_id!r} is {who.role.name}"
            )
        return who

    return dependency


Viewer = Annotated[Principal, Depends(require(Role.viewer))]
Operator = Annotated[Principal, Depends(require(Role.operator))]
Admin = Annotated[Principal, Depends(require(Role.admin))]
