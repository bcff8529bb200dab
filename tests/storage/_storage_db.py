"""Run a test body against a migrated database (the real migrations, a real engine)."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TypeVar

from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from lidar_ips.storage import migrate
from lidar_ips.storage.database import create_engine, session_maker

T = TypeVar("T")

Sessions = async_sessionmaker[AsyncSession]


def run_db(url: str, body: Callable[[Sessions], Awaitable[T]], *, migrated: bool = True) -> T:
    """``body(sessions)`` on a fresh event loop, with the schema at head unless told not."""

    async def run() -> T:
        engine = create_engine(url)
        try:
            if migrated:
                await migrate.upgrade(engine)
            return await body(session_maker(engine))
        finally:
            await engine.dispose()

    return asyncio.run(run())
