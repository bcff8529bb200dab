"""A stub gateway for the node-client tests (tests/ingest, tests/cli; ``tests/`` is on
``sys.path`` through its conftest.py).

:class:`StubGateway` is a real WebSocket server (websockets' asyncio server on 127.0.0.1,
port 0) in a thread of its own, so that tests can run the real client either in their own
event loop or through the CLI's ``asyncio.run``. It serves ``/api/v1/nodes/{id}/stream``,
checks ``Authorization: Bearer <token>`` at the handshake (401 missing, 403 wrong, 404
unknown node) and drives one :class:`~lidar_ips.ingest.link.GatewayLink` per node exactly as
the gateway's endpoint does: ``connected``, ``receive`` per message (replies sent, close
requests honoured), ``poll`` on a 20 ms timer, ``disconnected``, ``take_packets``. Faults to
order: drop (abort, no close frame) connection *i* after ``drop_after[i]`` DATA messages,
close every connection with ``close_code`` after its first message, or send no ACK on the
first ``silent_connections`` connections (a gateway gone quiet with TCP still up).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import re
import threading
import time
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass, field

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from lidar_ips.core.x2 import PacketBatch
from lidar_ips.ingest.link import GatewayLink, LinkConfig, LinkEvents
from lidar_ips.protocol import MAX_FRAME_BYTES, Ack, MessageType

_PATH = re.compile(r"/api/v1/nodes/([^/?]+)/stream")


@dataclass
class StubGateway:
    tokens: dict[str, str]
    link_config: LinkConfig = field(default_factory=LinkConfig)
    drop_after: list[int] = field(default_factory=list)
    close_code: int | None = None
    silent_connections: int = 0
    links: dict[str, GatewayLink] = field(default_factory=dict)
    batches: dict[str, list[PacketBatch]] = field(default_factory=dict)
    handshakes: int = 0
    connections: int = 0
    data_per_connection: list[int] = field(default_factory=list)
    port: int = 0

    def __post_init__(self) -> None:
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Future[None] | None = None
        self._thread = threading.Thread(target=self._run, name="stub gateway", daemon=True)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def packets(self, node_id: str) -> PacketBatch:
        return PacketBatch.concat(self.batches.get(node_id, []))

    # ------------------------------------------------------------------ thread

    def start(self) -> StubGateway:
        self._thread.start()
        assert self._ready.wait(10), "stub gateway did not start"
        return self

    def stop(self) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set_result, None)
        self._thread.join(10)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._serve())
        self._loop.close()

    async def _serve(self) -> None:
        self._stop = self._loop.create_future()
        async with serve(
            self._handler,
            "127.0.0.1",
            0,
            process_request=self._process_request,
            compression=None,
            max_size=MAX_FRAME_BYTES,
        ) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            await self._stop

    # ------------------------------------------------------------------ endpoint

    def _process_request(self, conn: ServerConnection, request: Request) -> Response | None:
        self.handshakes += 1
        m = _PATH.fullmatch(request.path)
        node = urllib.parse.unquote(m[1]) if m else None
        if node is None or node not in self.tokens:
            return conn.respond(404, "no such node\n")
        auth = request.headers.get("Authorization", "")
        if not auth.startswith("Bearer "):
            return conn.respond(401, "missing token\n")
        if not hmac.compare_digest(auth[7:].encode(), self.tokens[node].encode()):
            return conn.respond(403, "wrong token\n")
        return None

    async def _handler(self, ws: ServerConnection) -> None:
        m = _PATH.fullmatch(ws.request.path if ws.request else "")
        assert m is not None
        node = urllib.parse.unquote(m[1])
        link = self.links.setdefault(node, GatewayLink(node, self.link_config))
        index = self.connections
        self.connections += 1
        self.data_per_connection.append(0)
        link.connected(time.time())
        poller = asyncio.create_task(self._poll(ws, link, index < self.silent_connections))
        try:
            async for data in ws:
                assert isinstance(data, bytes), "the protocol has no text messages"
                if self.close_code is not None:
                    await ws.close(self.close_code, "stub gateway says no")
                    break
                if len(data) > 4 and data[4] == MessageType.DATA:
                    self.data_per_connection[index] += 1
                silent = index < self.silent_connections
                await self._act(ws, link.receive(data, time.time()), silent)
                self._collect(node, link)
                if index < len(self.drop_after) and (
                    self.data_per_connection[index] >= self.drop_after[index]
                ):
                    ws.transport.abort()  # a vanished peer: no close frame, acks lost
                    break
        except ConnectionClosed:
            pass  # the node went away (or was dropped): the link says what it had
        finally:
            poller.cancel()
            link.disconnected()
            self._collect(node, link)

    async def _poll(self, ws: ServerConnection, link: GatewayLink, silent: bool) -> None:
        while True:
            await asyncio.sleep(0.02)
            await self._act(ws, link.poll(time.time()), silent)

    @staticmethod
    async def _act(ws: ServerConnection, ev: LinkEvents, silent: bool = False) -> None:
        for reply in ev.replies:
            if not (silent and isinstance(reply, Ack)):
                await ws.send(reply.encode())
        if ev.close is not None:
            await ws.close(ev.close.code, ev.close.reason)

    def _collect(self, node: str, link: GatewayLink) -> None:
        for d in link.take_packets():
            self.batches.setdefault(node, []).append(d.batch)


@contextlib.contextmanager
def stub_gateways() -> Iterator[type[StubGateway]]:
    """A StubGateway class whose every instance made inside the block is stopped after it
    (a test's fixture: ``with stub_gateways() as make: yield make``)."""
    made: list[StubGateway] = []

    class Tracked(StubGateway):
        def __post_init__(self) -> None:
            super().__post_init__()
            made.append(self)

    try:
        yield Tracked
    finally:
        for g in made:
            g.stop()
