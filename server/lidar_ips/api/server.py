"""Running the gateway under uvicorn, for ``lidar-ips serve`` and ``lidar-ips demo``.

One process, one event loop: uvicorn serves the app of :func:`create_app`, and whatever the
command attaches (simulated nodes, a serial X2 wired to the gateway) runs as tasks on the
same loop once the gateway has started. SIGINT and SIGTERM set uvicorn's ``should_exit``:
the attached tasks are stopped first, then the lifespan closes the node sockets, finishes
every engine and writes every accepted pose. The command's exit status says which signal
ended it (0 for SIGTERM or the end of ``--seconds``, 130 for Ctrl-C).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from collections.abc import Callable, Coroutine, Generator
from types import FrameType

import uvicorn

from lidar_ips.api.app import create_app
from lidar_ips.api.gateway import Gateway
from lidar_ips.settings import Settings

log = logging.getLogger(__name__)

#: WebSocket messages above this are refused by uvicorn before the app sees them; the
#: node protocol's own limit (limits.max_frame_bytes) is lower and answered per frame.
WS_MAX_BYTES = 64 * 1024


class GatewayServer(uvicorn.Server):
    """uvicorn's server, with signals that stop it without re-raising them afterwards."""

    stop_signal: int | None = None

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        import threading

        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handle(sig: int, frame: FrameType | None) -> None:
            if self.should_exit and sig == signal.SIGINT:
                self.force_exit = True  # a second Ctrl-C: stop without waiting
            self.stop_signal = sig
            self.should_exit = True

        old = {s: signal.signal(s, handle) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def uvicorn_config(app: object, settings: Settings) -> uvicorn.Config:
    return uvicorn.Config(
        app,  # type: ignore[arg-type]
        host=settings.host,
        port=settings.port,
        ws="websockets-sansio",
        ws_max_size=WS_MAX_BYTES,
        ws_per_message_deflate=False,  # nodes send compressed-poor binary; save the CPU
        lifespan="on",
        # uvicorn's own lines (every socket opened) only when debugging; ours follow the
        # log_level setting.
        log_level="debug" if settings.log_level == "debug" else "warning",
        access_log=False,
        timeout_graceful_shutdown=10,
    )


Attached = Callable[[Gateway, str], Coroutine[object, object, None]]


async def run_gateway(
    settings: Settings,
    attach: Attached | None = None,
    *,
    seconds: float | None = None,
    on_listening: Callable[[str], None] | None = None,
) -> int | None:
    """Serve until a signal (or ``seconds``); returns the signal that stopped it, or None.

    ``attach(gateway, ws_base_url)`` runs once the gateway listens (it may run forever; it
    is cancelled at the stop). ``on_listening(http_base_url)`` is told where it listens.
    """
    app = create_app(settings)
    server = GatewayServer(uvicorn_config(app, settings))
    serving = asyncio.create_task(server.serve())
    while not server.started:
        if serving.done():
            await serving  # start-up failed: its error (uvicorn logged it)
            raise SystemExit(3)
        await asyncio.sleep(0.02)
    host, port = server.servers[0].sockets[0].getsockname()[:2]
    base = f"http://{host}:{port}"
    if on_listening is not None:
        on_listening(base)
    gw: Gateway = app.state.gateway
    tasks: list[asyncio.Task[None]] = []
    if attach is not None:
        tasks.append(asyncio.create_task(attach(gw, f"ws://{host}:{port}")))
    if seconds is not None:

        async def timer() -> None:
            await asyncio.sleep(seconds)
            server.should_exit = True

        tasks.append(asyncio.create_task(timer()))
    # Stop the attached work before uvicorn stops the gateway: a simulated node that is told
    # to stop flushes its ring while the gateway still acknowledges.
    while not server.should_exit and not serving.done():
        await asyncio.sleep(0.05)
        for t in tasks:
            if t.done() and not t.cancelled() and t.exception() is not None:
                log.error("attached task failed: %r", t.exception())
    for t in tasks:
        t.cancel()
    for t in tasks:
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await t
    server.should_exit = True
    await serving
    return server.stop_signal
