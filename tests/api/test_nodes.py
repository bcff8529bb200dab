"""Nodes over REST: register (token once, and it streams), status with live counters and
the last pose, changes, token rotation (the live stream closes), deletion, refusals."""

from __future__ import annotations

import asyncio
from pathlib import Path

from lidar_ips.credentials import Role

from ._rest import rest_gateway, site_document
from .test_live_path import _capture, _stream


def test_register_stream_status_rotate_delete(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await api.ok("POST", "/sites", json=site_document())
            made = await api.ok(
                "POST", "/nodes", json={"id": "cart-1", "site": "paper-room", "heading_deg": 90}
            )
            token = made["token"]
            assert token.startswith("lips_node_") and made["node"]["has_token"]
            assert made["node"]["site"] == "paper-room" and made["node"]["status"] == "registered"
            assert "token" not in await api.ok("GET", "/nodes/cart-1", Role.viewer)
            # The token works on the stream; while the session lives its counters show.
            await _stream(api.gw, "cart-1", token, _capture(seconds=2.0))
            await api.gw.gateway.writer.flush()
            node = await api.ok("GET", "/nodes/cart-1", Role.viewer)
            assert node["live"]["frames"] > 0 and node["live"]["poses"] > 0
            assert node["last_seen_at"] is not None
            assert node["last_pose"]["node"] == "cart-1" and node["last_pose"]["quality"]
            listed = await api.ok("GET", "/nodes?site=paper-room", Role.viewer)
            assert [n["id"] for n in listed] == ["cart-1"]
            changed = await api.ok("PATCH", "/nodes/cart-1", json={"heading_deg": None})
            assert changed["heading_deg"] is None and changed["site"] == "paper-room"
            rotated = await api.ok("POST", "/nodes/cart-1/token")
            assert rotated["token"] != token
            await api.ok("DELETE", "/nodes/cart-1")
            await api.error(404, "GET", "/nodes/cart-1", Role.viewer)

    asyncio.run(main())


def test_refusals(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await api.ok("POST", "/sites", json=site_document())
            body = {"id": "cart-2", "site": "paper-room"}
            await api.error(401, "POST", "/nodes", None, json=body)
            await api.error(403, "POST", "/nodes", Role.operator, json=body)
            await api.error(401, "GET", "/nodes", None)
            await api.error(404, "POST", "/nodes", json={"id": "cart-2", "site": "nowhere"})
            await api.ok("POST", "/nodes", json=body)
            assert "rotate" in await api.error(409, "POST", "/nodes", json=body)
            await api.error(422, "POST", "/nodes", json={"id": "a/b"})
            await api.error(422, "POST", "/nodes", json={"id": "x" * 65})
            await api.error(422, "POST", "/nodes", json={"id": "c", "heading_deg": "90"})
            await api.error(422, "PATCH", "/nodes/cart-2", json={"speed": 1})
            await api.error(403, "PATCH", "/nodes/cart-2", Role.operator, json={})
            await api.error(403, "POST", "/nodes/cart-2/token", Role.operator)
            await api.error(403, "DELETE", "/nodes/cart-2", Role.operator)
            await api.error(404, "POST", "/nodes/cart-9/token")
            await api.error(404, "PATCH", "/nodes/cart-9", json={})
            await api.error(404, "DELETE", "/nodes/cart-9")
            await api.error(404, "GET", "/nodes?site=nowhere", Role.viewer)

    asyncio.run(main())
