"""Alembic environment of lidar-ips (async engines: aiosqlite and asyncpg).

Two ways in:

* ``lidar-ips db ...`` and the gateway's start (``lidar_ips.storage.migrate``) hand over an
  open connection in ``config.attributes["connection"]``; the migration runs in its
  transaction.
* ``alembic -c migrations/alembic.ini ...`` (developers): the URL is ``-x url=...``, else
  the gateway's own settings (``LIDAR_IPS_DATABASE_URL``, ``LIDAR_IPS_CONFIG``, the default
  SQLite file); an engine is made for the run and disposed after it.

``render_as_batch``: SQLite cannot alter most of a table; batch mode rebuilds it, so later
migrations that alter columns work on both backends.
"""

from __future__ import annotations

import asyncio
from logging.config import fileConfig

from alembic import context
from sqlalchemy import pool
from sqlalchemy.engine import Connection

from lidar_ips.settings import load_settings
from lidar_ips.storage.database import create_engine
from lidar_ips.storage.models import Base

config = context.config
target_metadata = Base.metadata

if config.config_file_name is not None and not config.attributes.get("connection"):
    fileConfig(config.config_file_name, disable_existing_loggers=False)


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=True,
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def _url() -> str:
    url = context.get_x_argument(as_dictionary=True).get("url")
    return url if url else load_settings().resolved_database_url


async def _run_with_own_engine() -> None:
    engine = create_engine(_url(), poolclass=pool.NullPool)
    try:
        async with engine.begin() as connection:
            await connection.run_sync(_configure)
    finally:
        await engine.dispose()


def _offline() -> None:
    context.configure(
        url=_url(),
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
        render_as_batch=True,
    )
    with context.begin_transaction():
        context.run_migrations()


connection = config.attributes.get("connection")
if context.is_offline_mode():
    _offline()
elif connection is not None:
    _configure(connection)
else:
    asyncio.run(_run_with_own_engine())
