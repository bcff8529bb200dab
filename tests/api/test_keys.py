"""API keys over REST: admin only, the secret shown once and working, revocation at once."""

from __future__ import annotations

import asyncio
from pathlib import Path

from lidar_ips.credentials import Role

from ._rest import rest_gateway


def test_create_list_revoke(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            made = await api.ok("POST", "/keys", json={"name": "wall display", "role": "viewer"})
            assert made["secret"].startswith(f"lips_key_{made['id']}_")
            assert made["role"] == "viewer" and made["created_by"] == "admin-key"
            listed = await api.ok("GET", "/keys")
            assert made["id"] in [k["id"] for k in listed]
            assert all("secret" not in k for k in listed)
            # The new key works, as a viewer: reads yes, writes no.
            own = {"Authorization": f"Bearer {made['secret']}"}
            assert (await api.http.get("/sites", headers=own)).status_code == 200
            r = await api.http.post("/keys", headers=own, json={"name": "x", "role": "admin"})
            assert r.status_code == 403
            revoked = await api.ok("DELETE", f"/keys/{made['id']}")
            assert revoked["revoked_at"] is not None
            again = await api.ok("DELETE", f"/keys/{made['id']}")  # idempotent
            assert again["revoked_at"] == revoked["revoked_at"]
            assert (await api.http.get("/sites", headers=own)).status_code == 401

    asyncio.run(main())


def test_refusals(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path, limits={"max_body_bytes": 1024}) as api:
            body = {"name": "x", "role": "viewer"}
            await api.error(401, "POST", "/keys", None, json=body)
            await api.error(401, "GET", "/keys", None, headers={"Authorization": "Bearer nope"})
            forged = "lips_key_AAAAAAAA_" + "A" * 43
            await api.error(
                401, "GET", "/keys", None, headers={"Authorization": f"Bearer {forged}"}
            )
            for role in (Role.viewer, Role.operator):
                assert "admin" in await api.error(403, "POST", "/keys", role, json=body)
                await api.error(403, "GET", "/keys", role)
            await api.error(404, "DELETE", "/keys/AAAAAAAA")
            await api.error(422, "POST", "/keys", json={"name": "x", "role": "root"})
            await api.error(422, "POST", "/keys", json={**body, "extra": 1})
            await api.error(422, "POST", "/keys", json={"name": 5, "role": "viewer"})
            big = b'{"name": "' + b"x" * 2048 + b'", "role": "viewer"}'
            json_type = {"Content-Type": "application/json"}
            await api.error(413, "POST", "/keys", content=big, headers=json_type)

    asyncio.run(main())
