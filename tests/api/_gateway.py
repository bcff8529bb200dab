"""A real gateway for tests: uvicorn on 127.0.0.1 port 0, SQLite in a temporary folder."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import uvicorn

from lidar_ips.api.app import create_app
from lidar_ips.api.gateway import Gateway
from lidar_ips.core.site import Site
from lidar_ips.credentials import Role, new_api_key, new_node_token
from lidar_ips.settings import load_settings
from lidar_ips.storage import repository as repo


@dataclass
class Running:
    base: str  # http://127.0.0.1:PORT
    ws: str  # ws://127.0.0.1:PORT
    gateway: Gateway
    server: uvicorn.Server

    async def add_site(self, site: Site) -> None:
        async with self.gateway.sessions() as db:
            await repo.import_site(db, site)
            await db.commit()

    async def add_node(self, name: str, site: str) -> str:
        tok = new_node_token()
        async with self.gateway.sessions() as db:
            row = await repo.get_site(db, site)
            await repo.register_node(db, name, tok.digest, site_id=row.id)
            await db.commit()
        return tok.secret

    async def add_key(self, role: Role = Role.admin, name: str = "test") -> str:
        key = new_api_key()
        async with self.gateway.sessions() as db:
            await repo.create_api_key(
                db, name=name, prefix=key.key_id, key_hash=key.digest, role=role.name
            )
            await db.commit()
        return key.secret


@contextlib.asynccontextmanager
async def running_gateway(
    data_dir: Path, *, port: int = 0, **overrides: Any
) -> AsyncIterator[Running]:
    """``port`` 0: any free one; a fixed port lets a test restart the gateway where its
    nodes reconnect."""
    settings = load_settings(environ={}, data_dir=data_dir, port=port, workers=2, **overrides)
    app = create_app(settings)
    config = uvicorn.Config(
        app, host="127.0.0.1", port=port, log_level="warning", ws="websockets-sansio", lifespan="on"
    )
    server = uvicorn.Server(config)
    task = asyncio.create_task(server.serve())
    while not server.started:
        if task.done():
            task.result()  # raises the start-up error
        await asyncio.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield Running(
            f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", app.state.gateway, server
        )
    finally:
        server.should_exit = True
        await task
