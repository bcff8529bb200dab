"""The live path end to end over real sockets: a node streams a simulated capture through
the ingest protocol, poses arrive on the push socket and in the database, as the offline
engine computes them."""

from __future__ import annotations

import asyncio
import json
import time
import urllib.request
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from lidar_ips.core.engine import PositioningEngine
from lidar_ips.core.x2 import StreamDecoder
from lidar_ips.credentials import Role
from lidar_ips.ingest.uplink import NodeUplink
from lidar_ips.protocol import CloseCode
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render
from lidar_ips.storage import repository as repo

from ._gateway import Running, running_gateway

SCENE = build_scene("paper-room", seed=3, variant="nominal")


@cache
def _capture(path: str = "static:M", seconds: float = 3.0, seed: int = 1) -> Capture:
    traj = parse_path(path, SCENE.site, node_id="cart-1")
    return render(SCENE, "cart-1", traj, seconds, seed=seed)


def _offline(cap: Capture) -> dict[int, tuple[float, float]]:
    """Revolution -> (x, y) of every fix of the offline engine on ``cap``."""
    dec = StreamDecoder()
    eng = PositioningEngine(SCENE.site, "cart-1")
    recs = eng.feed(dec.feed_many([(p, t) for t, p in cap.records]))
    recs += eng.feed(dec.finish()) + eng.finish()
    return {r.revolution: (r.x_mm, r.y_mm) for r in recs if r.has_fix}


async def _pump(ws: ClientConnection, up: NodeUplink, now_us: int) -> None:
    """Read what the gateway sent (WELCOME, ACKs) without waiting; send what it triggers."""
    while True:
        try:
            msg = await asyncio.wait_for(ws.recv(), 0.001)
        except TimeoutError:
            return
        for out in up.on_message(msg if isinstance(msg, bytes) else msg.encode(), now_us):
            await ws.send(out)


async def _stream(
    gw: Running,
    node: str,
    token: str,
    cap: Capture,
    *,
    stop_after: int | None = None,
    up: NodeUplink | None = None,
    start: int = 0,
) -> tuple[NodeUplink, int]:
    """Stream ``cap``'s records from index ``start`` as a node would; returns where it
    stopped (after ``stop_after`` records the socket is dropped without a close)."""
    up = up or NodeUplink(boot_id=0x1234)
    headers = {"Authorization": f"Bearer {token}"}
    async with connect(f"{gw.ws}/api/v1/nodes/{node}/stream", additional_headers=headers) as ws:
        await ws.send(up.connect())
        msg = await ws.recv()
        for out in up.on_message(msg if isinstance(msg, bytes) else msg.encode(), 0):
            await ws.send(out)
        i = start
        for i, (t_us, payload) in enumerate(cap.records[start:], start):
            for out in up.feed_samples(payload, t_us, t_us):
                await ws.send(out)
            await _pump(ws, up, t_us)
            if stop_after is not None and i - start + 1 >= stop_after:
                ws.transport.abort()  # a Wi-Fi drop: no close frame
                return up, i + 1
        end = cap.records[-1][0] + 1_000_000
        for out in up.poll(end):
            await ws.send(out)
        deadline = time.monotonic() + 5
        while up.oldest_seq < up.next_seq and time.monotonic() < deadline:
            await _pump(ws, up, end)
            await asyncio.sleep(0.02)
    return up, len(cap.records)


async def _subscribe(gw: Running, key: str, into: list[dict[str, Any]]) -> asyncio.Task[None]:
    ws = await connect(
        f"{gw.ws}/api/v1/ws/poses?node=cart-1",
        additional_headers={"Authorization": f"Bearer {key}"},
    )

    async def read() -> None:
        try:
            async for text in ws:
                data = json.loads(text)
                into.extend(data if isinstance(data, list) else [data])
        except ConnectionClosed:
            pass

    return asyncio.create_task(read())


def test_a_streamed_capture_gives_the_offline_poses_live_and_in_the_database(
    tmp_path: Path,
) -> None:
    cap = _capture()
    pushed: list[dict[str, Any]] = []

    async def main() -> tuple[int, Any]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            key = await gw.add_key(Role.viewer)
            reader = await _subscribe(gw, key, pushed)
            await asyncio.sleep(0.1)
            await _stream(gw, "cart-1", token, cap)
            await gw.gateway.nodes.end("cart-1")  # finish the engine now, not after the grace
            await asyncio.sleep(0.2)
            reader.cancel()
        # the gateway stopped: everything it accepted is in the database
        async with running_gateway(tmp_path) as gw2, gw2.gateway.sessions() as db:
            node = await repo.get_node(db, "cart-1")
            page = await repo.pose_history(db, node.id, limit=1000)
            return node.id, page

    _, page = asyncio.run(main())
    offline = _offline(cap)
    assert len(offline) > 10
    # Node-side framing re-stamps each packet to the microsecond (docs/protocol.md), so the
    # gateway's engine sees times within 1 us of the offline decoder's: the same poses to
    # well under a millimetre.
    # The push socket may supersede poses that came in one burst (a capture streamed faster
    # than real time); each one it sent is the offline engine's pose of that revolution.
    live = [p for p in pushed if p["type"] == "pose" and p["x_mm"] is not None]
    assert live and live[-1]["revolution"] == max(offline)
    for p in live:
        x, y = offline[p["revolution"]]
        assert abs(p["x_mm"] - x) < 1.0 and abs(p["y_mm"] - y) < 1.0
        assert (
            p["node"] == "cart-1" and p["site"] == SCENE.site.name and p["quality"] != "acquiring"
        )
        assert p["t"].endswith("Z") and len(p["cov_mm2"]) == 3 and p["sigma_mm"] > 0
    # The database has every one of them.
    stored = {r.revolution: (r.x_mm, r.y_mm) for r in page.poses if r.x_mm is not None}
    assert stored.keys() == offline.keys()
    for rev, (x, y) in offline.items():
        assert abs(stored[rev][0] - x) < 1.0 and abs(stored[rev][1] - y) < 1.0
    statuses = [p for p in pushed if p["type"] == "node_status"]
    assert statuses and statuses[0]["state"] == "online"


def test_a_node_dropped_mid_stream_resends_and_nothing_is_lost_or_doubled(
    tmp_path: Path,
) -> None:
    cap = _capture(seconds=3.0)

    async def main() -> tuple[int, int, int, list[int]]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            up, at = await _stream(gw, "cart-1", token, cap, stop_after=len(cap.records) // 2)
            unacked = up.next_seq - up.oldest_seq
            up.disconnect()
            await asyncio.sleep(0.1)
            await _stream(gw, "cart-1", token, cap, up=up, start=at)
            c = gw.gateway.nodes.sessions["cart-1"].link.counters
            frames, lost = c.frames, c.frames_lost
            await gw.gateway.nodes.end("cart-1")
            await gw.gateway.writer.flush()
            async with gw.gateway.sessions() as db:
                node = await repo.get_node(db, "cart-1")
                page = await repo.pose_history(db, node.id, limit=1000)
            return frames, lost, unacked, [r.revolution for r in page.poses if r.x_mm is not None]

    frames, lost, unacked, revolutions = asyncio.run(main())
    assert unacked > 0  # the drop left frames to resend
    assert lost == 0
    assert frames > 20
    assert len(revolutions) == len(set(revolutions))  # nothing twice
    assert set(revolutions) == set(_offline(cap))  # nothing missing


@pytest.mark.parametrize(
    ("token_of", "code"),
    [
        (lambda t: None, CloseCode.UNAUTHORIZED),
        (lambda t: "not-a-token", CloseCode.UNAUTHORIZED),
        (lambda t: t[:-4] + "AAAA", CloseCode.FORBIDDEN),
    ],
)
def test_bad_node_credentials_are_refused_with_the_protocol_close_codes(
    tmp_path: Path, token_of: Any, code: CloseCode
) -> None:
    async def main() -> int | None:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            bad = token_of(token)
            headers = {"Authorization": f"Bearer {bad}"} if bad else {}
            async with connect(
                f"{gw.ws}/api/v1/nodes/cart-1/stream", additional_headers=headers
            ) as ws:
                with pytest.raises(ConnectionClosed) as info:
                    await ws.recv()
                return info.value.rcvd.code if info.value.rcvd else None

    assert asyncio.run(main()) == code


def test_an_unknown_node_is_refused(tmp_path: Path) -> None:
    async def main() -> int | None:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            headers = {"Authorization": f"Bearer {token}"}
            async with connect(
                f"{gw.ws}/api/v1/nodes/cart-9/stream", additional_headers=headers
            ) as ws:
                with pytest.raises(ConnectionClosed) as info:
                    await ws.recv()
                return info.value.rcvd.code if info.value.rcvd else None

    assert asyncio.run(main()) == CloseCode.UNKNOWN_NODE


def test_a_restarted_gateway_resumes_the_track_from_its_checkpoint(tmp_path: Path) -> None:
    """The node keeps streaming across a gateway restart: the new gateway loads the engine
    state, the link's resume point and the time base from the database, so its first pose
    is a tracking one, not a new acquisition, and the revolutions carry on."""
    cap = _capture(seconds=4.0)
    half = len(cap.records) // 2

    async def main() -> tuple[list[Any], int]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            up, at = await _stream(gw, "cart-1", token, cap, stop_after=half)
            up.disconnect()
        # the gateway stopped (its sessions ended with a checkpoint); a new one starts
        async with running_gateway(tmp_path) as gw:
            async with gw.gateway.sessions() as db:
                node = await repo.get_node(db, "cart-1")
                before = len((await repo.pose_history(db, node.id, limit=1000)).poses)
            await _stream(gw, "cart-1", token, cap, up=up, start=at)
            await gw.gateway.nodes.end("cart-1")
            await gw.gateway.writer.flush()
            async with gw.gateway.sessions() as db:
                page = await repo.pose_history(db, node.id, limit=1000)
        return sorted(page.poses, key=lambda p: p.id), before

    poses, before = asyncio.run(main())
    first_half, second_half = poses[:before], poses[before:]
    assert first_half and second_half
    assert first_half[0].quality in ("acquiring", "reinit")  # the first gateway acquired
    assert second_half[0].quality not in ("acquiring", "reinit"), second_half[0].quality
    assert second_half[0].revolution == max(p.revolution for p in first_half) + 1
    times = [p.t_us for p in sorted(poses, key=lambda p: p.revolution) if p.revolution]
    assert times == sorted(times)  # one timeline across the restart


def test_recorded_streams_replay_offline_and_old_measurements_are_purged(tmp_path: Path) -> None:
    cap = _capture(seconds=3.0)

    async def main() -> tuple[int, int, int, int]:
        async with running_gateway(tmp_path, record_raw_streams=True) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            await _stream(gw, "cart-1", token, cap)
            await gw.gateway.nodes.end("cart-1")
            await gw.gateway.writer.flush()
            kept_now = await gw.gateway.purge_old_measurements()
            deleted = await gw.gateway.purge_old_measurements(time.time() + 31 * 86400)
            async with gw.gateway.sessions() as db:
                node = await repo.get_node(db, "cart-1")
                stored = (await repo.pose_history(db, node.id, limit=1000)).poses
                left = sum([len(await repo.measurements_of(db, node.id, p.t_us)) for p in stored])
            return kept_now, deleted, len(stored), left

    kept_now, deleted, poses, left = asyncio.run(main())
    assert kept_now == 0 and deleted > 0
    assert poses > 10 and left == 0  # poses kept, their measurements gone
    (recording,) = (tmp_path / "recordings").glob("cart-1-*.x2t")
    from lidar_ips.ingest.replay import Replay

    replay = Replay(recording)
    eng = PositioningEngine(SCENE.site, "cart-1")
    fixes = [r for b in replay.batches() for r in eng.feed(b)] + eng.finish()
    assert {r.revolution for r in fixes if r.has_fix} == set(_offline(cap))


def test_bad_frames_are_counted_and_answered_and_never_stop_the_stream(tmp_path: Path) -> None:
    cap = _capture(seconds=2.0)
    rng = np.random.default_rng(21)

    async def main() -> tuple[Any, int, str]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            up = NodeUplink(boot_id=0x77)
            headers = {"Authorization": f"Bearer {token}"}
            url = f"{gw.ws}/api/v1/nodes/cart-1/stream"
            replies = 0
            async with connect(url, additional_headers=headers) as ws:
                await ws.send(up.connect())
                welcome = await ws.recv()
                assert isinstance(welcome, bytes)
                for out in up.on_message(welcome, 0):
                    await ws.send(out)
                for i, (t_us, payload) in enumerate(cap.records):
                    for out in up.feed_samples(payload, t_us, t_us):
                        await ws.send(out)
                    if i % 10 == 5:  # garbage between good frames: random, truncated, text
                        await ws.send(rng.bytes(int(rng.integers(1, 300))))
                        await ws.send(b"LI\x01\x00\x02")
                        await ws.send("not binary")
                    await _pump(ws, up, t_us)
                for out in up.poll(cap.records[-1][0] + 10**6):
                    await ws.send(out)
                deadline = time.monotonic() + 5
                while up.oldest_seq < up.next_seq and time.monotonic() < deadline:
                    await _pump(ws, up, 0)
                    await asyncio.sleep(0.02)
                replies = up.counters.errors_received
            c = gw.gateway.nodes.sessions["cart-1"].link.counters
            metrics = await asyncio.to_thread(
                lambda: urllib.request.urlopen(f"{gw.base}/metrics", timeout=5).read().decode()
            )
            await gw.gateway.nodes.end("cart-1")
            return c, replies, metrics

    counters, replies, metrics = asyncio.run(main())
    assert replies >= 1  # the node was told (ERROR, at most one per report interval)
    assert counters.bad_frames >= 3 * (len(cap.records) // 10)
    assert counters.frames_lost == 0 and counters.frames > 10  # every good frame delivered
    assert "lidar_ips_bad_frames_total" in metrics


def test_a_gateway_stopped_right_after_the_last_ack_has_stored_every_pose(tmp_path: Path) -> None:
    """What SIGTERM does (uvicorn's should_exit): the engines finish every acknowledged frame
    and the writer stores every pose before the process ends."""
    cap = _capture(seconds=3.0)

    async def main() -> set[int]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            up, _ = await _stream(gw, "cart-1", token, cap)
            assert up.oldest_seq == up.next_seq  # the gateway acknowledged every frame
        # stopped at once: no end of session, no flush asked for
        async with running_gateway(tmp_path) as gw, gw.gateway.sessions() as db:
            node = await repo.get_node(db, "cart-1")
            page = await repo.pose_history(db, node.id, limit=1000)
        return {p.revolution for p in page.poses if p.x_mm is not None}

    assert asyncio.run(main()) == set(_offline(cap))


def test_engine_none_publishes_the_stand_in_poses_instead_of_positions(tmp_path: Path) -> None:
    cap = _capture()
    pushed: list[dict[str, Any]] = []

    async def main() -> None:
        async with running_gateway(tmp_path, engine="none") as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            key = await gw.add_key(Role.viewer)
            reader = await _subscribe(gw, key, pushed)
            await asyncio.sleep(0.1)
            await _stream(gw, "cart-1", token, cap)
            await gw.gateway.nodes.end("cart-1")
            await asyncio.sleep(0.2)
            reader.cancel()

    asyncio.run(main())
    poses = [p for p in pushed if p["type"] == "pose"]
    cx, cy = SCENE.site.ref_xy().mean(axis=0)
    # 3 s of stamps cross 17 or 18 sixths of a second; the push may supersede some of them.
    assert poses and 16 <= poses[-1]["revolution"] <= 18
    for p in poses:
        assert p["quality"] == "ok" and abs(p["x_mm"] - cx) < 0.01 and abs(p["y_mm"] - cy) < 0.01
