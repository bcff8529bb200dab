"""Shared fixtures: real databases (a SQLite file per test, the local PostgreSQL).

PostgreSQL: ``TEST_POSTGRES_URL`` (default ``postgresql://postgres@127.0.0.1:5432/test``,
trust auth) is the administrative connection; each test run creates its own database
``lidar_ips_test_<pid>_<hex>`` there and drops it at the end, and each test starts from an
empty ``public`` schema. When the server cannot be reached the PostgreSQL cases are
skipped with the reason (``.ci/run`` starts the server first, so CI never skips them).
"""

from __future__ import annotations

import asyncio
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings
from sqlalchemy import text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.ext.asyncio import create_async_engine

# Property tests are seeded like the rest of the suite: the same examples on every run, so
# a red CI is a regression, not the luck of a draw. HYPOTHESIS_PROFILE=explore draws new
# examples each run (what a developer does after touching a parser), and scripts/fuzz runs
# 100,000 mutated cases per parser.
settings.register_profile("seeded", derandomize=True, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "seeded"))

PG_ADMIN_URL = os.environ.get("TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test")


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile the engine's kernels into the cache folder once, before any test: the
    gateways and commands the tests start as subprocesses then load them instead of each
    compiling on its first revolution (seconds each on a cold cache: a fresh CI machine)."""
    from lidar_ips.core._jit import warm_up

    warm_up()


async def _execute(url: str, *statements: str) -> None:
    """Run statements outside a transaction (CREATE DATABASE cannot run inside one)."""
    async_url = make_url(url).set(drivername="postgresql+asyncpg")
    engine = create_async_engine(
        async_url, isolation_level="AUTOCOMMIT", connect_args={"timeout": 5}
    )
    try:
        async with engine.connect() as conn:
            for statement in statements:
                await conn.execute(text(statement))
    finally:
        await engine.dispose()


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """A database of this test run on the local PostgreSQL (dropped after the run)."""
    name = f"lidar_ips_test_{os.getpid()}_{secrets.token_hex(4)}"
    try:
        asyncio.run(_execute(PG_ADMIN_URL, f'CREATE DATABASE "{name}"'))
    except (OSError, SQLAlchemyError, TimeoutError) as exc:
        pytest.skip(f"PostgreSQL unreachable at {PG_ADMIN_URL} ({exc}); start it with .ci/run")
    try:
        yield make_url(PG_ADMIN_URL).set(database=name).render_as_string(hide_password=False)
    finally:
        asyncio.run(_execute(PG_ADMIN_URL, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """An empty database, once a SQLite file and once the run's PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'lidar-ips.db'}"
    url: str = request.getfixturevalue("postgres_url")
    asyncio.run(_execute(url, "DROP SCHEMA public CASCADE", "CREATE SCHEMA public"))
    return url
