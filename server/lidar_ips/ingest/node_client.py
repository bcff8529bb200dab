"""The node side of the ingest protocol over a real WebSocket: ``lidar-ips node stream``.

:class:`NodeClient` streams a :class:`~lidar_ips.ingest.node_sources.NodeSource` (a capture,
a serial X2, a simulated node) to a gateway's ``/api/v1/nodes/{node_id}/stream`` through the
pure :class:`~lidar_ips.ingest.uplink.NodeUplink`, exactly as the firmware does
(docs/protocol.md): HELLO on every connection, the ring resent from WELCOME's resume point,
ACKs free the ring, a STATUS every ``status_interval_s``, a frame closed
``flush_after_us`` after its first packet.

Three tasks share the uplink on one event loop: the *pump* reads the source and frames it
(it never waits for the network on a live source: while the gateway is away the ring drops
its oldest frames; a source that is not live waits for ring space instead, so a replay runs
as fast as the gateway acknowledges and loses nothing); the *link* connects, converses and
reconnects; the *timers* close frames that waited ``flush_after_us``, send STATUS and
detect a dead link (frames outstanding and no ACK for ``ACK_TIMEOUT_MS``: TCP alone can take
minutes to notice a vanished peer). Every message goes out through one lock in the order it
was made, tagged with the connection it was made for: one made for a connection that has
since closed is not sent (a DATA frame stays in the ring and goes out again after the next
WELCOME), so a connection carries the resent ring first, then new frames, in ``seq`` order.

Reconnecting (docs/protocol.md, "Close codes"): after a failed attempt or a lost
connection the client waits 0.5 s, doubling per consecutive failure up to 30 s, each delay
+-25 % at random (so that nodes cut off together do not return together); the longest wait
is therefore 37.5 s, and a WELCOME resets the sequence. A normal close (1000) of a
connection that was welcomed and lasted a second reconnects at once; 4429 or HTTP 429
(rate limited) waits at least 30 s. A refusal that only a person can fix stops the client
with a :class:`~lidar_ips.errors.NodeLinkError` instead of retrying forever: a bad or wrong
token or an unknown node (HTTP 401/403/404 at the handshake, close 4401/4403/4404;
``NodeAuthError``), a protocol major the gateway does not speak (4426;
``NodeVersionError``), or a newer connection of the same node (4409; ``NodeReplacedError``).
With ``stop_on_refusal=False`` the client behaves as the firmware does and backs off 5 min.

A finite source ends with a clean stop: the open frame is closed and the client waits up
to ``final_ack_timeout_s`` (reconnecting if need be) until the gateway has acknowledged
every frame, then closes with 1000. :class:`StreamSummary` says what happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import secrets
import socket
import time
import urllib.parse
from dataclasses import dataclass, field

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI

from lidar_ips import __version__
from lidar_ips.errors import (
    NodeAuthError,
    NodeLinkError,
    NodeReplacedError,
    NodeVersionError,
)
from lidar_ips.ingest.node_sources import NodeSource, Stamping, node_clock_us
from lidar_ips.ingest.uplink import NodeUplink, UplinkConfig
from lidar_ips.protocol import (
    ACK_TIMEOUT_MS,
    DEFAULT_STATUS_INTERVAL_S,
    FIRMWARE_VERSION_BYTES,
    MAX_FRAME_BYTES,
    RECONNECT_JITTER_PERCENT,
    RECONNECT_MAX_MS,
    RECONNECT_MIN_MS,
    RECONNECT_SLOW_MS,
    VERSION_MAJOR,
    WELCOME_TIMEOUT_MS,
    CloseCode,
    ErrorCode,
)

logger = logging.getLogger(__name__)

STREAM_PATH = "/api/v1/nodes/{node_id}/stream"
"""The gateway's node ingest endpoint, below the gateway's base URL."""
FIRMWARE_VERSION = f"lidar-ips-py {__version__}"[:FIRMWARE_VERSION_BYTES]
"""What this client reports as its firmware in STATUS."""
USER_AGENT = f"lidar-ips-py/{__version__}"
STABLE_CONNECTION_S = 1.0
"""A welcomed connection closed normally after at least this long reconnects at once."""

_REFUSALS: dict[int, tuple[type[NodeLinkError], str]] = {
    CloseCode.UNAUTHORIZED: (NodeAuthError, "missing or malformed token"),
    CloseCode.FORBIDDEN: (NodeAuthError, "wrong token for node {node}"),
    CloseCode.UNKNOWN_NODE: (
        NodeAuthError,
        "no node {node} is registered (register it: lidar-ips node add {node})",
    ),
    CloseCode.VERSION_MISMATCH: (
        NodeVersionError,
        f"the gateway does not speak node ingest protocol {VERSION_MAJOR}.x",
    ),
    CloseCode.REPLACED: (NodeReplacedError, "a newer connection of node {node} took over"),
}
_HTTP_REFUSALS: dict[int, str] = {
    401: "missing or malformed token",
    403: "wrong token for node {node}",
    404: "no node {node} is registered, or no ingest endpoint at this URL",
}


def stream_url(gateway: str, node_id: str) -> str:
    """The stream endpoint of ``node_id`` below the gateway base URL ``ws[s]://HOST[:PORT]``
    (a path prefix, as behind a reverse proxy, is kept); ``NodeLinkError`` when malformed."""
    parts = urllib.parse.urlsplit(gateway)
    if parts.scheme not in ("ws", "wss") or not parts.hostname:
        raise NodeLinkError(
            f"gateway URL must be ws://HOST:PORT or wss://HOST[:PORT], got {gateway!r}"
        )
    if parts.query or parts.fragment:
        raise NodeLinkError(f"gateway URL takes no query or fragment, got {gateway!r}")
    if not node_id or not node_id.isprintable():
        raise NodeLinkError(f"node id must be printable and non-empty, got {node_id!r}")
    return gateway.rstrip("/") + STREAM_PATH.format(node_id=urllib.parse.quote(node_id, safe=""))


@dataclass(frozen=True)
class Backoff:
    """Reconnect delays (module docstring). ``min_s`` doubles per consecutive failure up to
    ``max_s``, then each is scaled by ``1 + U(-jitter, jitter)``; ``rate_limited_s`` is the
    least delay after 4429/HTTP 429, ``refused_s`` the delay after a refusal when the client
    does not stop on it."""

    min_s: float = RECONNECT_MIN_MS / 1000
    max_s: float = RECONNECT_MAX_MS / 1000
    jitter: float = RECONNECT_JITTER_PERCENT / 100
    rate_limited_s: float = 30.0
    refused_s: float = RECONNECT_SLOW_MS / 1000

    def delay_s(self, failures: int, rng: random.Random) -> float:
        """Seconds to wait after ``failures`` consecutive failed attempts (0 = the first)."""
        base = min(self.max_s, self.min_s * 2.0 ** min(failures, 32))
        return base * (1.0 + rng.uniform(-self.jitter, self.jitter))


@dataclass(frozen=True)
class NodeClientConfig:
    """One node's client. ``gateway``: base URL ``ws[s]://HOST[:PORT]``; ``token``: the
    node's token (sent as ``Authorization: Bearer``, never logged); ``boot_id``: the stream
    id (default: random per client, as the firmware draws one per boot); timeouts in s."""

    gateway: str
    node_id: str
    token: str
    uplink: UplinkConfig = field(default_factory=UplinkConfig)
    backoff: Backoff = field(default_factory=Backoff)
    firmware_version: str = FIRMWARE_VERSION
    boot_id: int | None = None
    stop_on_refusal: bool = True
    open_timeout_s: float = 10.0
    close_timeout_s: float = 2.0
    welcome_timeout_s: float = WELCOME_TIMEOUT_MS / 1000
    ack_timeout_s: float = ACK_TIMEOUT_MS / 1000
    final_ack_timeout_s: float = 10.0


@dataclass(frozen=True)
class StreamSummary:
    """What one run did. ``frames`` made (``packets`` in them), ``frames_sent`` (resends
    included; ``resent`` of them), ``bytes_sent`` (every message), ``reconnects``
    (connections after the first), ``acks`` received, ``unacked`` frames the gateway never
    acknowledged (left in the ring at the stop, or dropped from the full ring:
    ``ring_dropped``), ``dropped_packets`` X2 candidates the framer rejected,
    ``gateway_errors`` ERROR messages received."""

    frames: int
    packets: int
    frames_sent: int
    resent: int
    bytes_sent: int
    connections: int
    acks: int
    unacked: int
    ring_dropped: int
    dropped_packets: int
    gateway_errors: int

    @property
    def reconnects(self) -> int:
        return max(0, self.connections - 1)

    @property
    def complete(self) -> bool:
        """Every frame made was acknowledged."""
        return self.unacked == 0

    def line(self) -> str:
        verdict = "all acknowledged" if self.complete else f"{self.unacked} NOT acknowledged"
        return (
            f"{self.frames} frames ({self.packets} packets), {self.bytes_sent} bytes sent, "
            f"{self.resent} resent, {self.reconnects} reconnects, {self.acks} acks: {verdict}"
        )


@dataclass
class _Attempt:
    """How one connection attempt ended: ``delay_s`` None means "back off"."""

    welcomed: bool
    delay_s: float | None = None


class NodeClient:
    """One node streaming to one gateway; see the module docstring. Run it once::

    client = NodeClient(NodeClientConfig("ws://127.0.0.1:8000", "cart-1", token))
    summary = await client.run(capture_source("walk.x2t"))
    """

    def __init__(self, config: NodeClientConfig, *, rng: random.Random | None = None) -> None:
        self.config = config
        self.url = stream_url(config.gateway, config.node_id)
        boot_id = config.boot_id if config.boot_id is not None else secrets.randbits(32) or 1
        self.uplink = NodeUplink(boot_id, config.uplink)
        self.bytes_sent = 0
        self.bytes_in = 0
        self.status_sent = 0
        self.welcomes = 0
        self._rng = rng or random.Random()
        self._ws: ClientConnection | None = None
        self._gen = 0  # changes whenever a connection opens or closes
        self._send_lock = asyncio.Lock()
        self._wake = asyncio.Event()  # the timers recompute their deadlines
        self._acked = asyncio.Event()  # an ACK freed ring space
        self._start_us = node_clock_us()
        self._status_interval_us = DEFAULT_STATUS_INTERVAL_S * 1_000_000
        self._next_status_us = 0
        self._aborted_gen = -1
        self._stopping = False

    # ------------------------------------------------------------------ running

    async def run(self, source: NodeSource) -> StreamSummary:
        """Stream ``source`` until it ends (then the clean stop) or a refusal; the summary.

        Raises ``NodeLinkError`` subclasses for a refusal (module docstring) and whatever
        the source raises (``SourceError``, ``CaptureError``); cancelling stops at once.
        """
        self._start_us = node_clock_us()
        link = asyncio.create_task(self._link_loop(), name=f"node {self.config.node_id} link")
        timers = asyncio.create_task(self._timers(), name=f"node {self.config.node_id} timers")
        pump = asyncio.create_task(self._pump(source), name=f"node {self.config.node_id} pump")
        tasks = [pump, timers, link]
        try:
            await self._until(pump, link, None)
            await self._send(self.uplink.flush(), self._gen)  # the last, partial frame
            self._wake.set()
            drained = asyncio.create_task(self._drained())
            tasks.append(drained)
            if not await self._until(drained, link, self.config.final_ack_timeout_s):
                logger.warning(
                    "node %s: %d frames not acknowledged %.0f s after the source ended",
                    self.config.node_id,
                    len(self.uplink.ring),
                    self.config.final_ack_timeout_s,
                )
        finally:
            # An orderly close (1000) first, so the gateway does not wait for a dead peer.
            self._stopping = True
            ws = self._ws
            if ws is not None:
                with contextlib.suppress(Exception):
                    await ws.close(CloseCode.NORMAL, "node stopping")
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        return self.summary()

    def summary(self) -> StreamSummary:
        up = self.uplink
        c = up.counters
        return StreamSummary(
            frames=c.frames,
            packets=c.packets,
            frames_sent=c.frames_sent,
            resent=c.frames_resent,
            bytes_sent=self.bytes_sent,
            connections=self.welcomes,
            acks=c.acks,
            unacked=len(up.ring) + c.ring_dropped_frames,
            ring_dropped=c.ring_dropped_frames,
            dropped_packets=up.framer.dropped_packets,
            gateway_errors=c.errors_received,
        )

    @staticmethod
    async def _until(
        main: asyncio.Task[None], link: asyncio.Task[None], timeout: float | None
    ) -> bool:
        """Wait for ``main``; a link that fails for good ends the wait with its error.
        False on timeout."""
        done, _ = await asyncio.wait(
            {main, link}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED
        )
        if link in done:
            link.result()  # raises the refusal
            raise NodeLinkError("the node link ended unexpectedly")  # pragma: no cover
        if main in done:
            main.result()
            return True
        return False

    async def _drained(self) -> None:
        while self.uplink.ring:
            self._acked.clear()
            await self._acked.wait()

    # ------------------------------------------------------------------ pump

    async def _pump(self, source: NodeSource) -> None:
        up = self.uplink
        ring_bytes = up.config.ring_bytes
        receipt = source.stamping is Stamping.RECEIPT
        async with contextlib.aclosing(source):
            async for t_us, data in source:
                if not source.live:
                    # Room for this chunk's frames (+ headers) and the open frame, so a replay
                    # never makes the ring drop: it waits for the gateway instead.
                    need = 2 * len(data) + up.max_frame_bytes
                    while up.ring and up.ring_size + need > ring_bytes:
                        self._acked.clear()
                        await self._acked.wait()
                now = node_clock_us()
                if receipt:
                    out = up.feed_received(data, now if t_us is None else t_us)
                else:
                    out = up.feed_samples(data, t_us, now)
                self.bytes_in += len(data)
                await self._send(out, self._gen)
                self._wake.set()

    # ------------------------------------------------------------------ sending

    async def _send(self, messages: list[bytes], gen: int) -> None:
        """Send in order on the connection they were made for; otherwise drop them (DATA
        frames are in the ring and go out again after the next WELCOME)."""
        if not messages:
            return
        async with self._send_lock:
            ws = self._ws
            if ws is None or gen != self._gen:
                return
            try:
                for m in messages:
                    await ws.send(m)
                    self.bytes_sent += len(m)
            except ConnectionClosed:
                return

    # ------------------------------------------------------------------ link

    async def _link_loop(self) -> None:
        failures = 0
        backoff = self.config.backoff
        while not self._stopping:
            attempt = await self._attempt()
            if attempt.welcomed:
                failures = 0
            if attempt.delay_s is None:
                delay = backoff.delay_s(failures, self._rng)
                failures += 1
            else:
                delay = attempt.delay_s
            if delay > 0 and not self._stopping:
                logger.info("node %s: reconnecting in %.1f s", self.config.node_id, delay)
                await asyncio.sleep(delay)

    async def _attempt(self) -> _Attempt:
        cfg = self.config
        try:
            ws = await connect(
                self.url,
                additional_headers={"Authorization": f"Bearer {cfg.token}"},
                user_agent_header=USER_AGENT,
                compression=None,  # X2 data does not compress (docs/protocol.md, Transport)
                max_size=MAX_FRAME_BYTES,
                proxy=None,
                open_timeout=cfg.open_timeout_s,
                close_timeout=cfg.close_timeout_s,
            )
        except InvalidStatus as exc:
            return self._http_refusal(exc.response.status_code)
        except InvalidURI as exc:
            raise NodeLinkError(f"bad gateway URL {self.url!r}: {exc}") from exc
        except (OSError, TimeoutError, InvalidHandshake) as exc:
            logger.warning("node %s: cannot connect to %s: %s", cfg.node_id, self.url, exc)
            return _Attempt(False)
        opened = time.monotonic()
        try:
            welcomed = await self._converse(ws)
        finally:
            await ws.close()  # 1000 (a no-op when the gateway closed it)
        code, reason = ws.close_code, ws.close_reason or ""
        lasted = time.monotonic() - opened
        if code in _REFUSALS:
            return self._refusal(code, reason)
        if code == CloseCode.RATE_LIMITED:
            return _Attempt(welcomed, self.config.backoff.rate_limited_s)
        if self._stopping:
            return _Attempt(welcomed, 0.0)
        logger.warning(
            "node %s: connection to %s closed (%s%s)",
            cfg.node_id,
            self.url,
            code,
            f": {reason}" if reason else "",
        )
        if code == CloseCode.NORMAL and welcomed and lasted >= STABLE_CONNECTION_S:
            return _Attempt(True, 0.0)
        return _Attempt(welcomed)

    def _refusal(self, code: int, reason: str) -> _Attempt:
        kind, text = _REFUSALS[code]
        message = (
            f"gateway {self.config.gateway} refused node {self.config.node_id}: "
            + text.format(node=self.config.node_id)
            + f" (close code {code}{': ' + reason if reason else ''})"
        )
        if self.config.stop_on_refusal:
            raise kind(message, code)
        logger.error("%s; retrying in %.0f s", message, self.config.backoff.refused_s)
        return _Attempt(False, self.config.backoff.refused_s)

    def _http_refusal(self, status: int) -> _Attempt:
        cfg = self.config
        if status in _HTTP_REFUSALS:
            message = (
                f"gateway {cfg.gateway} refused node {cfg.node_id}: "
                + _HTTP_REFUSALS[status].format(node=cfg.node_id)
                + f" (HTTP {status})"
            )
            if cfg.stop_on_refusal:
                raise NodeAuthError(message, status)
            logger.error("%s; retrying in %.0f s", message, cfg.backoff.refused_s)
            return _Attempt(False, cfg.backoff.refused_s)
        logger.warning("node %s: gateway %s answered HTTP %d", cfg.node_id, self.url, status)
        if status == 429:
            return _Attempt(False, cfg.backoff.rate_limited_s)
        return _Attempt(False)

    async def _converse(self, ws: ClientConnection) -> bool:
        """HELLO, WELCOME, then messages until the connection closes; True if welcomed."""
        up = self.uplink
        _set_nodelay(ws)
        self._gen += 1
        gen = self._gen
        self._ws = ws
        welcomed = False
        try:
            await self._send([up.connect()], gen)
            resend: list[bytes] = []
            async with asyncio.timeout(self.config.welcome_timeout_s):
                while not up.streaming:
                    resend = self._handle(await ws.recv())
            welcomed = True
            await self._send(resend, gen)
            async for data in ws:
                await self._send(self._handle(data), gen)
        except TimeoutError:
            logger.warning(
                "node %s: no WELCOME from %s within %.0f s",
                self.config.node_id,
                self.url,
                self.config.welcome_timeout_s,
            )
        except ConnectionClosed:
            pass
        finally:
            up.disconnect()
            self._gen += 1
            self._ws = None
        return welcomed

    def _handle(self, data: str | bytes) -> list[bytes]:
        """One gateway message into the uplink; what to send in reply (the resent ring)."""
        up = self.uplink
        c = up.counters
        if isinstance(data, str):
            c.bad_gateway_messages += 1  # the protocol has no text messages
            return []
        errors, acks, was_streaming = c.errors_received, c.acks, up.streaming
        now = node_clock_us()
        out = up.on_message(data, now)
        if c.acks != acks:
            self._acked.set()
        if c.errors_received != errors and up.last_error is not None:
            e = up.last_error
            name = _error_name(e.code)
            logger.warning(
                "node %s: gateway rejected a message (%s, seq %s): %s",
                self.config.node_id,
                name,
                e.seq,
                e.reason,
            )
        if up.streaming and not was_streaming and up.welcome is not None:
            self.welcomes += 1
            self._status_interval_us = up.welcome.status_interval_s * 1_000_000
            self._next_status_us = now  # a STATUS right after the resend
            self._acked.set()  # WELCOME freed what the gateway already has
            self._wake.set()
            logger.info(
                "node %s: welcomed by %s, resuming at seq %d (%d frames to send)",
                self.config.node_id,
                self.url,
                up.welcome.resume_seq,
                len(out),
            )
        return out

    # ------------------------------------------------------------------ timers

    async def _timers(self) -> None:
        up = self.uplink
        ack_timeout_us = round(self.config.ack_timeout_s * 1e6)
        while True:
            now = node_clock_us()
            wait_s = 1.0  # the dead-link check
            due = up.flush_due_us()
            if due is not None:
                if due <= now:
                    await self._send(up.poll(now), self._gen)
                    continue
                wait_s = min(wait_s, (due - now) / 1e6)
            ws = self._ws
            if up.streaming and ws is not None:
                if now >= self._next_status_us:
                    self._next_status_us = now + self._status_interval_us
                    await self._send([self._status(now)], self._gen)
                    self.status_sent += 1
                    continue
                wait_s = min(wait_s, (self._next_status_us - now) / 1e6)
                if up.ack_overdue(now, ack_timeout_us) and self._aborted_gen != self._gen:
                    self._aborted_gen = self._gen
                    logger.warning(
                        "node %s: no ACK for %.1f s with %d frames outstanding: link dead",
                        self.config.node_id,
                        self.config.ack_timeout_s,
                        up.unacked_sent,
                    )
                    ws.transport.abort()  # a close handshake would wait on the dead peer
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(max(wait_s, 0.0)):
                    await self._wake.wait()

    def _status(self, now_us: int) -> bytes:
        return self.uplink.status(
            now_us,
            self.config.firmware_version,
            uptime_s=max(0, now_us - self._start_us) // 1_000_000,
        )


def _error_name(code: int) -> str:
    try:
        return ErrorCode(code).name
    except ValueError:  # a code from a newer minor: the node ignores what it does not know
        return str(code)


def _set_nodelay(ws: ClientConnection) -> None:
    """TCP_NODELAY: small frames leave at once instead of waiting for Nagle's timer
    (research note x2-protocol.md, section 4.2, pitfall 6)."""
    sock = ws.transport.get_extra_info("socket")
    if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
