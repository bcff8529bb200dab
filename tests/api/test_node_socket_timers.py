"""The node sockets' timers, served by the gateway's one ticker: a connection that never
says HELLO is closed with 4400, and frames fewer than ``ack_every_frames`` are acknowledged
by time; a socket that went away leaves the ticker."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from pathlib import Path

from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from lidar_ips.core.x2 import encode_packet
from lidar_ips.ingest.uplink import NodeUplink
from lidar_ips.protocol import Ack, CloseCode, decode_gateway_message
from lidar_ips.sim.scenes import build_scene

from ._gateway import running_gateway


def test_no_hello_is_closed_by_the_timer_and_few_frames_are_acked_by_time(tmp_path: Path) -> None:
    async def main() -> None:
        async with running_gateway(tmp_path) as gw:
            nodes = gw.gateway.nodes
            nodes.link_config = dataclasses.replace(nodes.link_config, hello_timeout_ms=300)
            scene = build_scene("paper-room", seed=1)
            await gw.add_site(scene.true_site())
            token = await gw.add_node("cart-1", scene.true_site().name)
            headers = {"Authorization": f"Bearer {token}"}
            url = f"{gw.ws}/api/v1/nodes/cart-1/stream"
            t0 = time.monotonic()
            async with connect(url, additional_headers=headers) as ws:
                try:
                    await asyncio.wait_for(ws.recv(), 5)
                    raise AssertionError("a message instead of a close")
                except ConnectionClosed as exc:
                    assert exc.rcvd is not None and exc.rcvd.code == CloseCode.BAD_HELLO
            assert 0.3 <= time.monotonic() - t0 < 2.0
            assert not gw.gateway.node_ticks  # the closed socket left the ticker

            # Three frames (< ack_every_frames = 16): the ACK comes by time (250 ms).
            up = NodeUplink(boot_id=0x77)
            packet = encode_packet(0x00, 0x0101, 0x0201, [1000, 1001])
            async with connect(url, additional_headers=headers) as ws:
                await ws.send(up.connect())
                welcome = await ws.recv()
                assert isinstance(welcome, bytes)
                for out in up.on_message(welcome, 0):
                    await ws.send(out)
                sent = time.monotonic()
                for k in range(3):
                    for out in up.feed_samples(packet, k * 20_000, k * 20_000):
                        await ws.send(out)
                    for out in up.poll(k * 20_000 + 100_000):
                        await ws.send(out)
                assert up.next_seq == 3
                reply = await asyncio.wait_for(ws.recv(), 2)
                assert isinstance(reply, bytes)
                ack = decode_gateway_message(reply)
                assert isinstance(ack, Ack) and ack.next_seq == 3
                assert time.monotonic() - sent >= 0.2
                assert len(gw.gateway.node_ticks) == 1

    asyncio.run(main())
