"""``GET /api/v1/me``: the calling key's id, name and role (what the page greys out)."""

from __future__ import annotations

import asyncio
from pathlib import Path

from lidar_ips.credentials import Role

from ._rest import rest_gateway


def test_me_names_the_key_and_its_role(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            for role in Role:
                me = await api.ok("GET", "/me", role)
                assert me["role"] == role.name and me["name"] == f"{role.name}-key"
                assert api.keys[role].startswith(f"lips_key_{me['key_id']}")
            await api.error(401, "GET", "/me", None)
            await api.error(401, "GET", "/me", headers={"Authorization": "Bearer lips_key_x"})

    asyncio.run(main())
