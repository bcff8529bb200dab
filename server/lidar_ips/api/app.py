"""``create_app(settings)``: the one place the gateway is wired together.

Routers are mounted under ``/api/v1`` (health and metrics at the root, where probes and
scrapers look); the lifespan starts the :class:`~lidar_ips.api.gateway.Gateway` (database,
writer, node manager) and stops it in reverse, flushing everything accepted. OpenAPI is at
``/openapi.json`` and its pages at ``/docs``. The floor-plan page (``web/`` in the
repository, ``lidar_ips/web`` in the installed package) is served at ``/``, after every API
route so it never shadows one.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request, Response
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from lidar_ips import __version__
from lidar_ips.api.errors import error_body, install_error_handlers
from lidar_ips.api.gateway import Gateway
from lidar_ips.api.routes import health, node_stream, push
from lidar_ips.settings import Settings

log = logging.getLogger(__name__)
API_PREFIX = "/api/v1"

#: extra routers (resource modules) mounted under /api/v1; each exposes ``router``
_RESOURCE_MODULES: tuple[str, ...] = ("keys", "me", "sites", "nodes", "calibrations", "poses")

#: the floor-plan page: plain files, no build step. In the repository lidar_ips/web links to
#: web/ (an editable install serves the working copy); a wheel carries the files themselves.
WEB_DIR = Path(__file__).resolve().parent.parent / "web"


def create_app(settings: Settings) -> FastAPI:
    """The gateway's ASGI app for ``settings`` (nothing starts until its lifespan runs)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        gw = await Gateway.start(settings)
        app.state.gateway = gw
        try:
            yield
        finally:
            await gw.stop()

    app = FastAPI(
        title="lidar-ips gateway",
        version=__version__,
        description=(
            "Indoor positioning from YDLIDAR X2 nodes: sites, reference points, calibrations, "
            "nodes and poses. Every endpoint but /healthz, /readyz and /metrics needs "
            "`Authorization: Bearer <API key>` (roles viewer < operator < admin)."
        ),
        lifespan=lifespan,
    )
    install_error_handlers(app)
    limit = settings.limits.max_body_bytes

    @app.middleware("http")
    async def body_limit(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        # Content-Length is checked before the body is read; a chunked body without one is
        # bounded by the server's own limit (h11_max_incomplete_event_size) and the schema.
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            return JSONResponse(
                error_body(413, "too_large", f"request body over the limit of {limit} bytes"),
                413,
            )
        return await call_next(request)

    app.include_router(health.router)
    app.include_router(node_stream.router, prefix=API_PREFIX)
    app.include_router(push.router, prefix=API_PREFIX)
    import importlib

    for name in _RESOURCE_MODULES:
        try:
            module = importlib.import_module(f"lidar_ips.api.routes.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"lidar_ips.api.routes.{name}":
                continue  # not built yet in this tree
            raise
        app.include_router(module.router, prefix=API_PREFIX)
    if (WEB_DIR / "index.html").is_file():
        app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
    else:  # a package built without its data files: the API still serves
        log.warning("the floor-plan page is missing from %s; serving the API only", WEB_DIR)
    return app
