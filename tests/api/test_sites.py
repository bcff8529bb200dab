"""Sites and reference points over REST: import and export of the site document, reference
edits as revisions (with their push messages), and every refusal with its status."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import yaml
from websockets.asyncio.client import connect

from lidar_ips.credentials import Role
from lidar_ips.site_document import parse_site

from ._rest import SITE, rest_gateway, site_document


def test_import_export_round_trip(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            doc = site_document()
            made = await api.ok("POST", "/sites", Role.operator, json=doc)
            assert made["created"] and made["revisions"] == len(SITE.reference_points)
            assert made["site"]["references"] == 3 and made["site"]["name"] == "paper-room"
            listed = await api.ok("GET", "/sites", Role.viewer)
            assert [x["name"] for x in listed] == ["paper-room"]
            exported = await api.ok("GET", "/sites/paper-room/document", Role.viewer)
            assert parse_site(exported) == parse_site(doc)
            # PUT the same document: nothing changes, no revision.
            same = await api.ok("PUT", "/sites/paper-room", Role.operator, json=doc)
            assert not same["created"] and same["revisions"] == 0
            # YAML with its content type; one reference moved: one revision.
            doc["reference_points"][0]["x"] += 10
            text = yaml.safe_dump(doc)
            moved = await api.ok(
                "PUT", "/sites/paper-room", Role.operator, content=text.encode(),
                headers={"Content-Type": "application/yaml"},
            )  # fmt: skip
            assert moved["revisions"] == 1
            revs = await api.ok("GET", "/sites/paper-room/references/A/revisions", Role.viewer)
            assert [r["revision"] for r in revs] == [1, 2]
            assert revs[1]["source"] == "document" and revs[1]["author"] == "operator-key"
            await api.ok("DELETE", "/sites/paper-room", Role.operator)
            await api.error(404, "GET", "/sites/paper-room", Role.viewer)

    asyncio.run(main())


def test_document_refusals(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path, limits={"max_body_bytes": 2_000_000}) as api:
            doc = site_document()
            await api.error(401, "POST", "/sites", None, json=doc)
            await api.error(403, "POST", "/sites", Role.viewer, json=doc)
            bad = site_document()
            bad["reference_points"][1]["id"] = "A"
            bad["reference_points"][2]["x"] = "12"
            msg = await api.error(422, "POST", "/sites", Role.operator, json=bad)
            assert "reference_points[1].id: duplicate id 'A'" in msg
            assert "reference_points[2].x: expected a number" in msg
            msg = await api.error(422, "POST", "/sites", content=b"{nope", headers={
                "Content-Type": "application/json"})  # fmt: skip
            assert "invalid JSON" in msg
            long_name = site_document("x" * 65)
            assert "name: at most 64" in await api.error(422, "POST", "/sites", json=long_name)
            assert "'/'" in await api.error(422, "POST", "/sites", json=site_document("a/b"))
            await api.ok("POST", "/sites", json=doc)
            assert "exists already" in await api.error(409, "POST", "/sites", json=doc)
            msg = await api.error(422, "PUT", "/sites/other", json=doc)
            assert "name: the document is site 'paper-room'" in msg
            # Over the site document's own limit (1 MiB) but under the body limit: 413.
            padded = json.dumps({**doc, "$schema": "x" * 1_100_000}).encode()
            await api.error(413, "POST", "/sites", content=padded)
            await api.error(404, "GET", "/sites/nowhere/document", Role.viewer)
            await api.error(404, "DELETE", "/sites/nowhere")

    asyncio.run(main())


async def _revisions(ws_url: str, key: str, into: list[dict[str, Any]]) -> asyncio.Task[None]:
    ws = await connect(f"{ws_url}/api/v1/ws/poses", additional_headers={
        "Authorization": f"Bearer {key}"})  # fmt: skip

    async def read() -> None:
        async with ws:
            async for text in ws:
                msg = json.loads(text)
                for m in msg if isinstance(msg, list) else [msg]:
                    if m["type"] == "reference_revision":
                        into.append(m)

    return asyncio.create_task(read())


def test_reference_edits(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await api.ok("POST", "/sites", json=site_document())
            seen: list[dict[str, Any]] = []
            reader = await _revisions(api.gw.ws, api.keys[Role.viewer], seen)
            refs = await api.ok("GET", "/sites/paper-room/references", Role.viewer)
            assert [r["id"] for r in refs] == ["A", "B", "C"]
            pole = {"id": "P", "kind": "pole", "x_mm": 2000.0, "y_mm": 4000, "radius_mm": 30}
            made = await api.ok("POST", "/sites/paper-room/references", Role.operator, json=pole)
            assert made["revision"] == 1 and made["source"] == "user"
            assert made["author"] == "operator-key"
            moved = await api.ok(
                "PATCH", "/sites/paper-room/references/P", Role.operator,
                json={"x_mm": 2100, "note": "re-surveyed"},
            )  # fmt: skip
            assert moved["revision"] == 2 and moved["x_mm"] == 2100 and moved["y_mm"] == 4000
            one = await api.ok("GET", "/sites/paper-room/references/P", Role.viewer)
            assert one == moved
            gone = await api.ok("DELETE", "/sites/paper-room/references/P", Role.operator)
            assert gone["deleted"] and gone["revision"] == 3
            await api.error(404, "GET", "/sites/paper-room/references/P", Role.viewer)
            history = await api.ok("GET", "/sites/paper-room/references/P/revisions")
            assert [(r["revision"], r["deleted"], r["note"]) for r in history] == [
                (1, False, None), (2, False, "re-surveyed"), (3, True, None)]  # fmt: skip
            everything = await api.ok("GET", "/sites/paper-room/revisions", Role.viewer)
            assert len(everything) == 6
            for _ in range(100):
                if len(seen) >= 3:
                    break
                await asyncio.sleep(0.02)
            reader.cancel()
            # A slow reader may see only the newest message about P (latest state wins).
            assert seen and seen[-1]["ref_id"] == "P" and seen[-1]["deleted"]
            assert seen[-1]["site"] == "paper-room" and seen[-1]["revision"] == 3

    asyncio.run(main())


def test_reference_refusals(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await api.ok("POST", "/sites", json=site_document())
            base = "/sites/paper-room/references"
            plate = {"id": "Q", "kind": "plate", "x_mm": 1000, "y_mm": 1000, "facing_deg": 90}
            await api.error(401, "POST", base, None, json=plate)
            await api.error(403, "POST", base, Role.viewer, json=plate)
            await api.error(403, "PATCH", f"{base}/A", Role.viewer, json={"x_mm": 1})
            await api.error(403, "DELETE", f"{base}/A", Role.viewer)
            await api.error(404, "POST", "/sites/nowhere/references", json=plate)
            await api.error(404, "PATCH", f"{base}/Z", json={"x_mm": 1})
            await api.error(404, "GET", f"{base}/Z/revisions")
            assert "exists" in await api.error(409, "POST", base, json={**plate, "id": "A"})
            # strict types, no unknown fields, kind rules, site rules
            await api.error(422, "POST", base, json={**plate, "x_mm": "1000"})
            await api.error(422, "POST", base, json={**plate, "x_mm": True})
            await api.error(422, "POST", base, json={**plate, "colour": "red"})
            assert "facing_deg: required" in await api.error(
                422, "POST", base, json={k: v for k, v in plate.items() if k != "facing_deg"}
            )
            assert "radius_mm: not allowed" in await api.error(
                422, "POST", base, json={**plate, "radius_mm": 20})  # fmt: skip
            msg = await api.error(422, "POST", base, json={**plate, "x_mm": 74.6, "y_mm": 1406})
            assert "would make the site invalid" in msg and "apart" in msg
            await api.error(422, "PATCH", f"{base}/A", json={"x_mm": None})
            await api.error(409, "PATCH", f"{base}/A", json={})
            # Three references are the minimum: deleting one is a conflict.
            assert "at least" in await api.error(409, "DELETE", f"{base}/A")

    asyncio.run(main())
