"""Poses over REST: latest per node, history by time range (ISO or µs) with cursor pages and
decimation, and the CSV and GeoJSON exports, on poses written by the gateway's own writer."""

from __future__ import annotations

import asyncio
import csv
import io
import json
from pathlib import Path

import pytest

from lidar_ips.api import services
from lidar_ips.credentials import Role
from lidar_ips.storage import repository as repo
from lidar_ips.storage.writer import PoseWrite

from ._rest import Rest, rest_gateway, site_document

T0_US = 1_800_000_000_000_000  # 2027-01-15T08:00:00Z
STEP_US = 166_667  # 6 Hz
N = 60


async def _poses(api: Rest) -> None:
    """Nodes cart-1 (N poses, the first two acquiring) and cart-2 (one pose)."""
    await api.ok("POST", "/sites", json=site_document())
    for name in ("cart-1", "cart-2"):
        await api.ok("POST", "/nodes", json={"id": name, "site": "paper-room"})
    async with api.gw.gateway.sessions() as db:
        ids = {n: (await repo.get_node(db, n)).id for n in ("cart-1", "cart-2")}
        site_id = (await repo.get_site(db, "paper-room")).id
    for i in range(N):
        fix = i >= 2
        api.gw.gateway.writer.add_pose(
            PoseWrite(
                node_id=ids["cart-1"], site_id=site_id, t_us=T0_US + i * STEP_US, revolution=i,
                quality="ok" if fix else "acquiring", x_mm=1000.0 + i if fix else None,
                y_mm=2000.0 if fix else None, heading_deg=90.0, sigma_mm=12.5 if fix else None,
                cov_xx=100.0 if fix else None, cov_xy=0.0 if fix else None,
                cov_yy=90.0 if fix else None, residual_rms_mm=3.0, refs_used=("A", "B", "C"),
            )
        )  # fmt: skip
    api.gw.gateway.writer.add_pose(
        PoseWrite(ids["cart-2"], site_id, T0_US, 0, "ok", 5.0, 6.0, 0.0, 9.0, 1.0, 0.0, 1.0,
                  1.0, ("A",))
    )  # fmt: skip
    await api.gw.gateway.writer.flush()


def test_latest_history_pages_decimation(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await _poses(api)
            latest = await api.ok("GET", "/poses/latest", Role.viewer)
            assert {p["node"]: p["revolution"] for p in latest} == {"cart-1": N - 1, "cart-2": 0}
            assert await api.ok("GET", "/poses/latest?site=paper-room", Role.viewer) == latest
            await api.error(404, "GET", "/poses/latest?site=nowhere", Role.viewer)
            # Pages of 25: every pose exactly once, in order.
            seen: list[int] = []
            cursor = None
            while True:
                q = "limit=25" + (f"&cursor={cursor}" if cursor else "")
                page = await api.ok("GET", f"/nodes/cart-1/poses?{q}", Role.viewer)
                seen += [p["revolution"] for p in page["poses"]]
                cursor = page["next_cursor"]
                if cursor is None:
                    break
            assert seen == list(range(N))
            first = (await api.ok("GET", "/nodes/cart-1/poses?limit=1"))["poses"][0]
            assert first["x_mm"] is None and first["quality"] == "acquiring"
            assert first["t"].startswith("2027-01-15T08:00:00") and first["t_us"] == T0_US
            # ISO and µs bounds select the same range [10, 20).
            lo, hi = T0_US + 10 * STEP_US, T0_US + 20 * STEP_US
            by_us = await api.ok("GET", f"/nodes/cart-1/poses?start_us={lo}&end_us={hi}")
            iso_lo = repo.from_us(lo).isoformat()
            iso_hi = repo.from_us(hi).isoformat().replace("+00:00", "Z")
            by_iso = await api.ok(
                "GET", "/nodes/cart-1/poses", params={"start": iso_lo, "end": iso_hi}
            )
            assert [p["revolution"] for p in by_us["poses"]] == list(range(10, 20))
            assert by_iso == by_us
            # One pose per second (6 Hz): about N / 6.
            dec = await api.ok("GET", "/nodes/cart-1/poses?every_us=1000000")
            assert 9 <= len(dec["poses"]) <= 11
            await api.error(401, "GET", "/nodes/cart-1/poses", None)
            await api.error(404, "GET", "/nodes/cart-9/poses")
            await api.error(422, "GET", "/nodes/cart-1/poses?limit=0")
            await api.error(422, "GET", "/nodes/cart-1/poses?cursor=nope")
            await api.error(422, "GET", "/nodes/cart-1/poses?start=yesterday")
            await api.error(422, "GET", "/nodes/cart-1/poses?every_us=0")

    asyncio.run(main())


def test_exports(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await _poses(api)
            r = await api.call("GET", "/nodes/cart-1/poses/export?format=csv", Role.viewer)
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
            assert "cart-1-poses.csv" in r.headers["content-disposition"]
            rows = list(csv.DictReader(io.StringIO(r.text)))
            assert len(rows) == N and rows[0]["x_mm"] == "" and rows[5]["x_mm"] == "1005.0"
            assert rows[5]["refs_used"] == "A B C" and rows[5]["quality"] == "ok"
            r = await api.call("GET", "/nodes/cart-1/poses/export?format=geojson&every_us=500000")
            assert r.headers["content-type"].startswith("application/geo+json")
            fc = json.loads(r.text)
            assert fc["type"] == "FeatureCollection" and fc["lidar_ips"]["units"] == "mm"
            feats = fc["features"]
            assert 19 <= len(feats) <= 21 and feats[0]["geometry"] is None
            last = feats[-1]
            assert last["geometry"]["type"] == "Point" and len(last["geometry"]["coordinates"]) == 2
            props = last["properties"]
            assert set(props) >= {"t", "quality", "sigma", "refs"}
            assert props["sigma"] == 12.5 and props["refs"] == ["A", "B", "C"]
            empty = await api.call(
                "GET", f"/nodes/cart-1/poses/export?format=geojson&end_us={T0_US}"
            )
            assert json.loads(empty.text)["features"] == []
            await api.error(404, "GET", "/nodes/cart-9/poses/export")
            await api.error(422, "GET", "/nodes/cart-1/poses/export?format=xml")
            await api.error(401, "GET", "/nodes/cart-1/poses/export", None)

    asyncio.run(main())


def test_export_streams_more_than_a_page(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Several database pages make one export, each pose once."""
    monkeypatch.setattr(services, "EXPORT_PAGE", 7)

    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await _poses(api)
            r = await api.call("GET", "/nodes/cart-1/poses/export?format=geojson")
            revs = [f["properties"]["t"] for f in json.loads(r.text)["features"]]
            assert len(revs) == N == len(set(revs))
            r = await api.call("GET", "/nodes/cart-1/poses/export")
            assert len(r.text.strip().splitlines()) == N + 1

    asyncio.run(main())
