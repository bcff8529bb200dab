"""``GET /api/v1/me``: who the caller's key is, so a page can show what its role allows.

The floor-plan page asks once after sign-in and greys out what the role cannot do, with the
reason; the server still checks the role on every request.
"""

from __future__ import annotations

from fastapi import APIRouter

from lidar_ips.api import schemas as s
from lidar_ips.api.deps import Viewer

router = APIRouter(tags=["keys"])


@router.get(
    "/me",
    summary="The calling key: its public id, name and role",
    responses=s.errors(401),
)
async def me(who: Viewer) -> s.WhoAmI:
    return s.WhoAmI(key_id=who.key_id, name=who.name, role=who.role.name)
