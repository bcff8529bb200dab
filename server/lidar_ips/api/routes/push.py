"""Live push: ``/api/v1/ws/poses`` and the tickets browsers open it with.

A subscriber gets JSON text messages, each one object or a list of objects, with a
``type``: ``pose`` (one per node revolution), ``node_status`` (online, offline, counters,
the node's STATUS figures), later ``reference_revision``. On connecting it first gets the
last pose and status of every live node. A slow subscriber is never queued without bound:
it gets the latest message per node (``lidar_ips.push``), the ones in between superseded.

Credentials: ``Authorization: Bearer <API key>`` (integrations), or ``?ticket=`` from
``POST /api/v1/ws/tickets`` (browsers, which cannot set headers on a WebSocket). Filters:
``?site=A&site=B`` and ``?node=N`` (repeatable).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket
from pydantic import BaseModel, ConfigDict
from starlette.websockets import WebSocketState

from lidar_ips.api.deps import GatewayDep, Viewer, authenticate, principal_for_key_id
from lidar_ips.api.gateway import Gateway
from lidar_ips.credentials import (
    TICKET_TTL_S,
    AuthError,
    bearer,
    check_ticket,
    issue_ticket,
)
from lidar_ips.push import Filter, Message

log = logging.getLogger(__name__)
router = APIRouter(tags=["live"])

#: WebSocket close codes of the push socket
CLOSE_UNAUTHORIZED = 4401
PUSH_INTERVAL_S = 0.01
"""A subscriber gets at most one message per this interval (a JSON list when several things
changed): 100 messages a second, under a browser's 60 frames, whatever the fleet's size."""


class TicketOut(BaseModel):
    model_config = ConfigDict(extra="forbid")
    ticket: str
    expires_in_s: int


@router.post(
    "/ws/tickets",
    summary="A short-lived ticket to open the push socket from a browser",
    responses={401: {"description": "missing or invalid API key"}},
)
async def create_ticket(gw: GatewayDep, who: Viewer) -> TicketOut:
    t = issue_ticket(gw.secret, who.key_id, who.role, time.time(), TICKET_TTL_S)
    return TicketOut(ticket=t, expires_in_s=TICKET_TTL_S)


def _initial(gw: Gateway) -> list[Message]:
    out: list[Message] = []
    for s in gw.nodes.sessions.values():
        out.append(s.status_message("online" if s.ctx.name in gw.node_sockets else "offline"))
        if s.last_pose is not None:
            out.append(s.last_pose)
    return out


@router.websocket("/ws/poses")
async def poses_socket(websocket: WebSocket) -> None:
    gw: Gateway = websocket.app.state.gateway
    await websocket.accept()
    try:
        ticket = websocket.query_params.get("ticket")
        async with gw.sessions() as db:
            if ticket:
                t = check_ticket(gw.secret, ticket, time.time())
                await principal_for_key_id(db, t.key_id)
            else:
                await authenticate(db, bearer(websocket.headers.get("authorization")))
    except AuthError as exc:
        await websocket.close(CLOSE_UNAUTHORIZED, str(exc)[:120])
        return
    sites = websocket.query_params.getlist("site")
    nodes = websocket.query_params.getlist("node")
    flt = Filter(
        sites=frozenset(sites) if sites else None, nodes=frozenset(nodes) if nodes else None
    )
    sub = gw.hub.subscribe(flt, initial=_initial(gw))

    async def watch_close() -> None:
        # A subscriber sends nothing we need; reading is how a close is noticed. Closing the
        # subscription wakes the sender below, which then ends (no task per message).
        try:
            while True:
                msg = await websocket.receive()
                if msg["type"] == "websocket.disconnect":
                    return
        finally:
            gw.hub.unsubscribe(sub)

    watcher = asyncio.create_task(watch_close())
    try:
        while True:
            batch: list[Any] = await sub.next_batch()
            if watcher.done():
                break  # the client went away: nothing more to send
            if not batch:
                if sub.closed:
                    break
                continue
            text = json.dumps(batch[0] if len(batch) == 1 else batch, separators=(",", ":"))
            await websocket.send_text(text)
            # At most one message per PUSH_INTERVAL_S: what comes meanwhile goes out as one
            # batch (a WebSocket send costs far more than a pose in it). The first message
            # after a quiet spell still goes at once.
            await asyncio.sleep(PUSH_INTERVAL_S)
    except Exception as exc:  # the client went away mid-send
        log.debug("push subscriber gone: %r", exc)
    finally:
        code = 1001 if sub.closed else 1000  # closed here, the client still on: shutdown
        gw.hub.unsubscribe(sub)
        watcher.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await watcher
        if websocket.client_state == WebSocketState.CONNECTED:
            with contextlib.suppress(Exception):
                await websocket.close(code)
