"""The REST resources over a real gateway: httpx against uvicorn on port 0, a key per role."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from lidar_ips.credentials import Role
from lidar_ips.sim.scenes import build_scene
from lidar_ips.site_document import site_to_document

from ._gateway import Running, running_gateway

SITE = build_scene("paper-room", seed=3, variant="nominal").site


def site_document(name: str | None = None) -> dict[str, Any]:
    """The paper room's site document (optionally renamed), without its nodes."""
    doc = site_to_document(SITE)
    doc["nodes"] = []
    if name is not None:
        doc["name"] = name
    return doc


@dataclass
class Rest:
    gw: Running
    http: httpx.AsyncClient
    keys: dict[Role, str]

    def auth(self, role: Role | None = Role.admin) -> dict[str, str]:
        return {} if role is None else {"Authorization": f"Bearer {self.keys[role]}"}

    async def call(
        self, method: str, path: str, role: Role | None = Role.admin, **kwargs: Any
    ) -> httpx.Response:
        headers = {**self.auth(role), **kwargs.pop("headers", {})}
        return await self.http.request(method, path, headers=headers, **kwargs)

    async def ok(self, method: str, path: str, role: Role | None = Role.admin, **kw: Any) -> Any:
        """The JSON of a 2xx response (fails the test with the body otherwise)."""
        r = await self.call(method, path, role, **kw)
        assert r.is_success, f"{method} {path}: {r.status_code} {r.text}"
        return r.json() if r.content else None

    async def error(
        self, status: int, method: str, path: str, role: Role | None = Role.admin, **kw: Any
    ) -> str:
        """The message of an error response, which must have ``status`` and the error body."""
        r = await self.call(method, path, role, **kw)
        assert r.status_code == status, f"{method} {path}: {r.status_code} {r.text}"
        body = r.json()
        assert set(body) == {"error"} and body["error"]["status"] == status, body
        assert "Traceback" not in r.text
        message: str = body["error"]["message"]
        return message


@contextlib.asynccontextmanager
async def rest_gateway(data_dir: Path, **overrides: Any) -> AsyncIterator[Rest]:
    async with running_gateway(data_dir, **overrides) as gw:
        keys = {role: await gw.add_key(role, name=f"{role.name}-key") for role in Role}
        async with httpx.AsyncClient(base_url=f"{gw.base}/api/v1", timeout=30) as http:
            yield Rest(gw, http, keys)
