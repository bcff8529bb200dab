"""Calibrations over REST: upload (checked against the site), list, get, apply, withdraw;
and a calibration run driven as the wizard drives it, with a node streaming on the points."""

from __future__ import annotations

import asyncio
import json
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from websockets.asyncio.client import connect

from lidar_ips.core.calibration import Calibration
from lidar_ips.core.engine import MAX_TRACK_GAP_S
from lidar_ips.credentials import Role
from lidar_ips.ingest.uplink import NodeUplink
from lidar_ips.sim.x2_emulator import Capture

from ._rest import SITE, Rest, rest_gateway, site_document
from .test_live_path import _capture, _pump


def _document(site: str = "paper-room", **changes: Any) -> bytes:
    """An (uncalibrated) calibration document of the paper room named ``site``."""
    doc = Calibration.uncalibrated(replace(SITE, name=site)).to_document()
    return json.dumps({**doc, **changes}).encode()


def test_upload_list_apply(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await api.ok("POST", "/sites", json=site_document())
            base = "/sites/paper-room/calibrations"
            up = await api.ok("POST", f"{base}?label=first", Role.operator, content=_document())
            cal = up["calibration"]
            assert cal["label"] == "first" and not cal["in_force"] and cal["source"] == "upload"
            assert isinstance(up["warnings"], list)
            got = await api.ok("GET", f"{base}/{cal['id']}", Role.viewer)
            assert got["document"]["site_name"] == "paper-room"
            applied = await api.ok("POST", f"{base}/{cal['id']}/apply", Role.operator)
            assert applied["calibration_id"] == cal["id"] and applied["pending_nodes"] == []
            listed = await api.ok("GET", base, Role.viewer)
            assert [c["in_force"] for c in listed] == [True]
            site = await api.ok("GET", "/sites/paper-room", Role.viewer)
            assert site["calibration_in_force"] == cal["id"]
            off = await api.ok("DELETE", "/sites/paper-room/calibration", Role.operator)
            assert off["calibration_id"] is None
            assert (await api.ok("GET", "/sites/paper-room"))["calibration_in_force"] is None

    asyncio.run(main())


def test_upload_refusals(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await api.ok("POST", "/sites", json=site_document())
            await api.ok("POST", "/sites", json=site_document("elsewhere"))
            base = "/sites/paper-room/calibrations"
            await api.error(401, "POST", base, None, content=_document())
            await api.error(403, "POST", base, Role.viewer, content=_document())
            await api.error(404, "POST", "/sites/nowhere/calibrations", content=_document())
            msg = await api.error(409, "POST", "/sites/elsewhere/calibrations", content=_document())
            assert "does not fit site 'elsewhere'" in msg
            assert "invalid JSON" in await api.error(422, "POST", base, content=b"{")
            assert "body" in await api.error(422, "POST", base, content=_document(method="magic"))
            await api.error(404, "GET", f"{base}/999")
            await api.error(404, "POST", f"{base}/999/apply")
            other = await api.ok(
                "POST", "/sites/elsewhere/calibrations", content=_document("elsewhere")
            )
            # A calibration of another site is not found under this one.
            await api.error(404, "GET", f"{base}/{other['calibration']['id']}")
            await api.error(422, "GET", f"{base}/x")

    asyncio.run(main())


async def _scanned(api: Rest, url: str, point: str, timeout_s: float = 20.0) -> dict[str, Any]:
    """The run's status once ``point`` has a scan: the engine works behind the socket, and
    on a busy machine its last revolutions can come seconds after the stream ends."""
    deadline = time.monotonic() + timeout_s
    while True:
        live: dict[str, Any] = await api.ok("GET", url, Role.viewer)
        if any(p["point"] == point and p["scans"] > 0 for p in live["points"]):
            return live
        assert time.monotonic() < deadline, f"no scan at {point} in {timeout_s} s: {live}"
        await asyncio.sleep(0.1)


async def _stand(api: Rest, token: str, cap: Capture, up: NodeUplink) -> None:
    """Stream ``cap`` at its own pace (a node standing on a point): the poses' gateway times
    then fall inside the point's window, as they do for a real node."""
    headers = {"Authorization": f"Bearer {token}"}
    url = f"{api.gw.ws}/api/v1/nodes/cart-1/stream"
    async with connect(url, additional_headers=headers) as ws:
        await ws.send(up.connect())
        msg = await ws.recv()
        for out in up.on_message(msg if isinstance(msg, bytes) else msg.encode(), 0):
            await ws.send(out)
        t0 = time.monotonic()
        first = cap.records[0][0]
        for t_us, payload in cap.records:
            delay = (t_us - first) * 1e-6 - (time.monotonic() - t0)
            if delay > 0:
                await asyncio.sleep(delay)
            for out in up.feed_samples(payload, t_us, t_us):
                await ws.send(out)
            await _pump(ws, up, t_us)
        deadline = time.monotonic() + 5
        while up.oldest_seq < up.next_seq and time.monotonic() < deadline:
            await _pump(ws, up, cap.records[-1][0])
            await asyncio.sleep(0.02)
    await asyncio.sleep(0.3)  # the last revolutions through the engine and the writer


def test_calibration_run(tmp_path: Path) -> None:
    async def main() -> None:
        async with rest_gateway(tmp_path) as api:
            await api.ok("POST", "/sites", json=site_document())
            node = await api.ok("POST", "/nodes", json={"id": "cart-1", "site": "paper-room"})
            token = node["token"]
            runs = "/sites/paper-room/calibration-runs"
            await api.error(403, "POST", runs, Role.viewer, json={"node": "cart-1", "point": "M"})
            assert "not a calibration point" in await api.error(
                422, "POST", runs, json={"node": "cart-1", "point": "Z"})  # fmt: skip
            await api.error(404, "POST", runs, json={"node": "cart-9", "point": "M"})
            run = await api.ok("POST", runs, Role.operator, json={"node": "cart-1", "point": "M"})
            assert run["status"] == "running" and run["current_point"] == "M"
            await api.error(409, "POST", runs, json={"node": "cart-1", "point": "M"})
            url = f"{runs}/{run['id']}"
            # The first stand includes the engine's acquisition (about 2 s without ranges).
            await _stand(
                api, token, _capture("static:M", seconds=3.0, seed=2), NodeUplink(boot_id=1)
            )
            live = await _scanned(api, url, "M")
            m = live["points"][0]
            assert (
                m["point"] == "M" and m["scans"] > 0 and set(m["observations"]) <= {"A", "B", "C"}
            )
            assert sum(m["observations"].values()) >= m["scans"]
            # Per reference, live: the mean range and its residual against the point.
            mark = next(c for c in SITE.calibration_points if c.id == "M")
            assert [r["ref"] for r in m["references"]] == sorted(m["observations"])
            for r in m["references"]:
                ref = next(x for x in SITE.reference_points if x.id == r["ref"])
                assert r["ranges"] == m["observations"][r["ref"]]
                assert r["expected_mm"] == pytest.approx(math.hypot(ref.x - mark.x, ref.y - mark.y))
                assert r["residual_mm"] == pytest.approx(r["range_mm"] - r["expected_mm"])
                # The simulated X2 is calibrated only by the scene's nominal biases: ranges
                # within a few cm of the truth, with mm-level noise (not a constant).
                assert abs(r["residual_mm"]) < 100 and 0 < r["range_sd_mm"] < 50, r
            # Carried to the next point: here a new stream (boot) per point, so each capture's
            # clock can start at zero.
            for boot, point in enumerate(("N", "J"), 2):
                # Carried to the next mark: a node is off its stream for a while (here it
                # teleports, so the pause must be long enough, MAX_TRACK_GAP_S, for the
                # engine to re-acquire rather than track a jump of a metre).
                await asyncio.sleep(MAX_TRACK_GAP_S + 0.5)
                await api.ok("POST", f"{url}/point", Role.operator, json={"point": point})
                cap = _capture(f"static:{point}", seconds=3.0, seed=2)
                await _stand(api, token, cap, NodeUplink(boot_id=boot))
                await _scanned(api, url, point)
            done = await api.call("POST", f"{url}/finish", Role.operator, json={"method": "joint"})
            body = done.json()
            assert done.status_code == 200, body
            assert body["status"] == "finished" and body["result_calibration_id"] is not None
            assert [p["point"] for p in body["points"]] == ["M", "N", "J"]
            assert all(p["scans"] > 0 and p["finished_at"] for p in body["points"])
            # Closed points keep their per-reference figures (the report's "before").
            assert all(
                sum(r["ranges"] for r in p["references"]) >= p["scans"] for p in body["points"]
            )
            cal = await api.ok(
                "GET", f"/sites/paper-room/calibrations/{body['result_calibration_id']}"
            )
            assert cal["source"] == "run" and cal["method"] == "joint"
            applied = await api.ok("POST", f"{url}/apply", Role.operator)
            assert applied["calibration_id"] == cal["id"]
            await api.error(409, "POST", f"{url}/finish", json={})
            await api.error(409, "POST", f"{url}/point", json={"point": "M"})
            await api.error(404, "GET", "/sites/paper-room/calibration-runs/999")

    asyncio.run(main())
