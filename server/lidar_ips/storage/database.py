"""The async database engine: SQLite (aiosqlite) or PostgreSQL (asyncpg).

:func:`create_engine` takes any SQLAlchemy URL of either backend (the async driver is
chosen here, :func:`lidar_ips.settings.async_database_url`). SQLite gets, on every
connection:

* ``journal_mode=WAL``: readers (the API) never block the writer (the batched writer) and
  the writer never blocks them;
* ``synchronous=NORMAL``: in WAL mode a commit survives a crash of the gateway; a power cut
  may lose the last commits but never corrupts the file (the SQLite documentation's
  recommended pairing for WAL);
* ``foreign_keys=ON`` (SQLite leaves them off) and ``busy_timeout=5000`` ms, so a second
  process (``lidar-ips db``, a backup) waits instead of failing at once.

PostgreSQL keeps its defaults (fsync on). Engines are created by the app factory or the
command line, never at import, and must be disposed (``await engine.dispose()``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import event
from sqlalchemy.engine import make_url
from sqlalchemy.ext.asyncio import AsyncEngine, AsyncSession, async_sessionmaker
from sqlalchemy.ext.asyncio import create_async_engine as _create_async_engine

from lidar_ips.settings import async_database_url

SQLITE_PRAGMAS = (
    "PRAGMA journal_mode=WAL",
    "PRAGMA synchronous=NORMAL",
    "PRAGMA foreign_keys=ON",
    "PRAGMA busy_timeout=5000",
)


def _sqlite_on_connect(dbapi_connection: Any, _record: Any) -> None:
    # The sqlite3 module opens transactions itself, late and without telling SQLAlchemy,
    # which breaks SAVEPOINT; with its handling off, SQLAlchemy emits BEGIN (below). The
    # recipe of SQLAlchemy's SQLite dialect documentation ("Serializable isolation").
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    try:
        for pragma in SQLITE_PRAGMAS:
            cursor.execute(pragma)
    finally:
        cursor.close()


READ_ONLY = "lidar_ips_read_only"
"""Execution option of a session that only reads (:func:`reading`)."""


def _sqlite_on_begin(conn: Any) -> None:
    # A deferred transaction that reads and then writes while another connection commits
    # cannot wait for the write lock: SQLite refuses to upgrade a stale read snapshot
    # ("database is locked" at once, busy_timeout notwithstanding). So every transaction
    # takes the write lock at BEGIN (IMMEDIATE, which waits up to busy_timeout), except
    # those declared read-only (:func:`reading`): those stay deferred and, in WAL mode,
    # never block nor wait for a writer, however long they read (an export).
    read_only = conn.get_execution_options().get(READ_ONLY, False)
    conn.exec_driver_sql("BEGIN" if read_only else "BEGIN IMMEDIATE")


async def reading(session: AsyncSession) -> None:
    """Declare, before its first statement, that ``session`` only reads (SQLite: a deferred
    transaction that never holds the write lock; nothing changes on PostgreSQL)."""
    await session.connection(execution_options={READ_ONLY: True})


def is_sqlite(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite"


def create_engine(url: str, **kwargs: Any) -> AsyncEngine:
    """An async engine for ``url`` (any SQLite or PostgreSQL URL), pragmas applied.

    For SQLite the file's folder is created. ``kwargs`` go to SQLAlchemy's
    ``create_async_engine`` (``echo=True`` to see the SQL).
    """
    async_url = async_database_url(url)
    if is_sqlite(async_url):
        database = make_url(async_url).database
        if database:
            Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        engine = _create_async_engine(async_url, **kwargs)
        event.listen(engine.sync_engine, "connect", _sqlite_on_connect)
        event.listen(engine.sync_engine, "begin", _sqlite_on_begin)
        return engine
    # pool_pre_ping: a PostgreSQL restart leaves dead connections in the pool; checking
    # one costs a round trip per checkout, small beside a batch of writes.
    kwargs.setdefault("pool_pre_ping", True)
    return _create_async_engine(async_url, **kwargs)


def session_maker(engine: AsyncEngine) -> async_sessionmaker[AsyncSession]:
    """Sessions whose rows stay readable after commit (the API maps them afterwards)."""
    return async_sessionmaker(engine, expire_on_commit=False)
