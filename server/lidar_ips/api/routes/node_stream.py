"""The node stream: ``/api/v1/nodes/{node_id}/stream`` (docs/protocol.md).

The handler is thin: it authenticates the node, gets the node's :class:`NodeSession` from
the gateway's node manager, and then only moves bytes: every binary message to
``session.receive``, a 50 ms tick to ``session.poll``, and what they return back to the node.
Nothing it does costs more than the link's O(1) per frame; decoding and positioning run on
the engine workers.

Refusals are WebSocket closes with the protocol's codes (the socket is accepted first, so
that a node sees the code and knows whether to retry): 4401 no or malformed token, 4403
wrong token, 4404 unknown node or a node without a site, 4409 replaced by a newer
connection of the same node, 4429 too many connection attempts, 1001 gateway shutting down.
A node that goes away keeps its session (engine, link, time base) for ``RESUME_GRACE_S``, so
a quick reconnect resumes exactly where it was.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from lidar_ips.api.gateway import Gateway
from lidar_ips.core.calibration import Calibration
from lidar_ips.credentials import AuthError, bearer, matches, parse_secret
from lidar_ips.errors import LidarIpsError, NotFoundError
from lidar_ips.ingest.link import LinkEvents
from lidar_ips.ingest.sessions import NodeContext
from lidar_ips.protocol import CloseCode
from lidar_ips.storage import repository as repo
from lidar_ips.storage.models import SiteRow

log = logging.getLogger(__name__)
router = APIRouter(tags=["nodes"])

RESUME_GRACE_S = 30.0


class _RefusedError(Exception):
    def __init__(self, code: CloseCode, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


def _rate_limited(gw: Gateway, node_id: str, now: float) -> bool:
    attempts = [t for t in gw.connection_attempts.get(node_id, []) if now - t < 60.0]
    attempts.append(now)
    gw.connection_attempts[node_id] = attempts[-1000:]
    return len(attempts) > gw.settings.limits.connection_attempts_per_minute


async def _context(gw: Gateway, node_id: str, authorization: str | None) -> tuple[NodeContext, int]:
    """Authenticate and load what the node's session needs; _RefusedError with the close code."""
    try:
        token = bearer(authorization)
        parse_secret(token, "node")
    except AuthError as exc:
        raise _RefusedError(CloseCode.UNAUTHORIZED, str(exc)) from None
    async with gw.sessions() as db:
        try:
            node = await repo.get_node(db, node_id)
        except NotFoundError:
            raise _RefusedError(
                CloseCode.UNKNOWN_NODE, f"no node {node_id!r} is registered"
            ) from None
        if node.token_hash is None or not matches(token, node.token_hash):
            raise _RefusedError(CloseCode.FORBIDDEN, f"wrong token for node {node_id!r}")
        if node.site_id is None:
            raise _RefusedError(
                CloseCode.UNKNOWN_NODE, f"node {node_id!r} is not assigned to a site"
            )
        site_row = await db.get(SiteRow, node.site_id)
        if site_row is None:
            raise _RefusedError(CloseCode.UNKNOWN_NODE, f"the site of node {node_id!r} is gone")
        site = await repo.load_site(db, site_row.name)
        cal_row = await repo.calibration_in_force(db, node.site_id)
        calibration = None
        if cal_row is not None:
            try:
                calibration = Calibration.from_document(cal_row.document)
            except LidarIpsError as exc:
                log.error(
                    "node %s: calibration %d of site %s unusable (%s); running uncalibrated",
                    node_id,
                    cal_row.id,
                    site.name,
                    exc,
                )
        checkpoint = await repo.load_checkpoint(db, node.id)
        state: dict[str, Any] | None = None
        if checkpoint is not None and checkpoint.calibration_id == (
            cal_row.id if cal_row is not None else None
        ):
            state = dict(checkpoint.state)
        ctx = NodeContext(
            node_pk=node.id,
            name=node.name,
            site_id=node.site_id,
            site=site,
            calibration=calibration,
            calibration_id=cal_row.id if (cal_row is not None and calibration) else None,
            checkpoint=state,
        )
        return ctx, node.id


@router.websocket("/nodes/{node_id}/stream")
async def node_stream(websocket: WebSocket, node_id: str) -> None:
    gw: Gateway = websocket.app.state.gateway
    await websocket.accept()
    now = time.time()
    try:
        if _rate_limited(gw, node_id, time.monotonic()):
            raise _RefusedError(CloseCode.RATE_LIMITED, "too many connection attempts; back off")
        ctx, node_pk = await _context(gw, node_id, websocket.headers.get("authorization"))
    except _RefusedError as exc:
        log.warning("node %s refused (%d): %s", node_id, exc.code, exc.reason)
        await websocket.close(int(exc.code), exc.reason[:120])
        return

    session = gw.nodes.session(ctx)
    grace = gw.nodes.pending_end.pop(node_id, None)
    if grace is not None:
        grace.cancel()
    send_lock = asyncio.Lock()
    me = object()

    async def close(code: int, reason: str) -> None:
        async with send_lock:
            if websocket.client_state == WebSocketState.CONNECTED:
                await websocket.close(code, reason)

    old = gw.node_sockets.get(node_id)
    if old is not None:
        await old(int(CloseCode.REPLACED), "a newer connection of this node took over")
    gw.node_sockets[node_id] = close
    gw.nodes.sockets[node_id] = me
    client = websocket.client
    remote = f"{client.host}:{client.port}" if client is not None else None
    async with gw.sessions() as db:
        row = await repo.open_session(db, node_pk, gateway=gw.owner, remote=remote)
        db_session_id = row.id
        await db.commit()
    session.connected(now)
    gw.hub.publish(session.status_message("online"))
    log.info("node %s connected from %s", node_id, remote)

    async def send(ev: LinkEvents) -> bool:
        """Send the replies; False once the link asked to close."""
        async with send_lock:
            for reply in ev.replies:
                await websocket.send_bytes(reply.encode())
        if ev.status is not None:
            gw.hub.publish(session.status_message("online"))
        if ev.close is not None:
            await close(int(ev.close.code), ev.close.reason[:120])
            return False
        return True

    m = gw.metrics
    received_bytes = 0
    c0 = session.link.counters  # a session (and its link) can outlive one connection
    published = [c0.frames, c0.duplicates, c0.frames_lost, 0]  # what the metrics hold already

    def publish_counts() -> None:
        # Counters go to the metrics once per tick, not per frame (each inc takes a lock).
        c = session.link.counters
        now_counts = (c.frames, c.duplicates, c.frames_lost, received_bytes)
        for i, (metric, value) in enumerate(
            zip(
                (m.frames, m.duplicate_frames, m.lost_frames, m.frame_bytes),
                now_counts,
                strict=True,
            )
        ):
            if value != published[i]:
                metric.inc(value - published[i])
                published[i] = value

    replying: set[asyncio.Task[None]] = set()

    async def send_from_tick(ev: LinkEvents) -> None:
        try:
            await send(ev)
        except Exception as exc:  # the socket went meanwhile: the receive loop ends it
            log.debug("node %s: a timer reply was not sent: %r", node_id, exc)

    def on_tick(now_s: float) -> None:
        """The gateway's ticker, every TICK_S: metrics, and what the link's timer says
        (an ACK due by time, a close for a missing HELLO), sent from a task of its own."""
        publish_counts()
        ev = session.poll(now_s)
        if ev.replies or ev.status is not None or ev.close is not None:
            task = asyncio.create_task(send_from_tick(ev))
            replying.add(task)
            task.add_done_callback(replying.discard)

    gw.node_ticks[me] = on_tick
    close_code: int | None = None
    close_reason = ""
    try:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                close_code = int(msg.get("code", 1000))
                close_reason = str(msg.get("reason") or "")
                break
            data = msg.get("bytes")
            if data is None:  # a text message: not our protocol
                data = str(msg.get("text", "")).encode("utf-8", "replace")[:64] or b"\x00"
            received_bytes += len(data)
            ev = session.receive(data, time.time())
            for bad in ev.bad:
                m.bad_frames.labels(kind=type(bad.error).__name__).inc()
            # Most frames need no reply: skip the send lock for them (this runs per frame).
            if (ev.replies or ev.status is not None or ev.close is not None) and not await send(ev):
                close_code = int(ev.close.code) if ev.close is not None else None
                close_reason = ev.close.reason if ev.close is not None else ""
                break
    except WebSocketDisconnect as exc:
        close_code = exc.code
    except RuntimeError:  # the socket was closed by us (replaced, shutting down)
        pass
    finally:
        gw.node_ticks.pop(me, None)
        for task in list(replying):
            with contextlib.suppress(Exception):
                await task
        publish_counts()
        session.disconnected()
        owner = gw.nodes.sockets.get(node_id) is me
        if owner:
            gw.node_sockets.pop(node_id, None)
            gw.nodes.sockets.pop(node_id, None)
        c = session.link.counters
        counters = {
            "frames": c.frames,
            "duplicate_frames": c.duplicates,
            "missing_frames": c.frames_lost,
            "bad_frames": c.bad_frames,
            "packets": c.packets,
            "bytes": c.bytes,
            "revolutions": session.poses_published,
        }
        try:
            async with gw.sessions() as db:
                await repo.close_session(
                    db, db_session_id, counters, close_code=close_code, close_reason=close_reason
                )
                await db.commit()
        except Exception:  # the database being down must not leak the session
            log.exception("node %s: recording the end of its session failed", node_id)
        log.info("node %s disconnected (%s %s)", node_id, close_code, close_reason)
        if owner:
            gw.hub.publish(session.status_message("offline", close_code=close_code))
            gw.nodes.end_later(node_id, RESUME_GRACE_S)
