"""The push socket's life cycle: a subscriber that leaves is forgotten, and the hub closing
(the gateway shutting down) closes every subscriber's socket with 1001 after what was
pending has gone out."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from lidar_ips.credentials import Role

from ._gateway import Running, running_gateway


async def _until(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.01)


@contextlib.asynccontextmanager
async def _subscribed(gw: Running) -> AsyncIterator[ClientConnection]:
    """A viewer's push socket, once the hub has it as a subscriber."""
    key = await gw.add_key(Role.viewer)
    headers = {"Authorization": f"Bearer {key}"}
    async with connect(f"{gw.ws}/api/v1/ws/poses", additional_headers=headers) as ws:
        await _until(lambda: gw.gateway.hub.subscribers == 1)
        yield ws


def test_a_subscriber_that_leaves_is_unsubscribed(tmp_path: Path) -> None:
    async def main() -> None:
        async with running_gateway(tmp_path) as gw:
            hub = gw.gateway.hub
            async with _subscribed(gw) as ws:
                hub.publish({"type": "pose", "site": "s", "node": "a", "x_mm": 1.0})
                assert json.loads(await ws.recv())["node"] == "a"
            await _until(lambda: hub.subscribers == 0)

    asyncio.run(main())


def test_the_hub_closing_sends_what_is_pending_then_closes_with_1001(tmp_path: Path) -> None:
    async def main() -> None:
        async with running_gateway(tmp_path) as gw:
            hub = gw.gateway.hub
            async with _subscribed(gw) as ws:
                hub.publish({"type": "pose", "site": "s", "node": "b", "x_mm": 2.0})
                hub.close()
                got: list[dict[str, object]] = []
                try:
                    while True:
                        data = json.loads(await ws.recv())
                        got += data if isinstance(data, list) else [data]
                except ConnectionClosed as exc:
                    assert exc.rcvd is not None and exc.rcvd.code == 1001
                assert [m["node"] for m in got] == ["b"]

    asyncio.run(main())


def test_changes_in_quick_succession_go_out_as_one_list(tmp_path: Path) -> None:
    async def main() -> None:
        async with running_gateway(tmp_path) as gw:
            hub = gw.gateway.hub
            async with _subscribed(gw) as ws:
                hub.publish({"type": "pose", "site": "s", "node": "first", "x_mm": 0.0})
                first = json.loads(await ws.recv())
                assert isinstance(first, dict) and first["node"] == "first"  # at once, alone
                for i in range(20):  # one by one, the loop free between them, in ~5 ms
                    hub.publish({"type": "pose", "site": "s", "node": f"n{i}", "x_mm": 1.0})
                    await asyncio.sleep(0.00025)
                seen: list[str] = []
                messages = 0
                while len(seen) < 20:
                    data = json.loads(await asyncio.wait_for(ws.recv(), 2))
                    seen += [m["node"] for m in (data if isinstance(data, list) else [data])]
                    messages += 1
                assert seen == [f"n{i}" for i in range(20)]
                assert messages <= 10, messages  # batched by the push interval, not 20 sends

    asyncio.run(main())
