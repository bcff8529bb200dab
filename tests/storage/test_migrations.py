"""The Alembic migrations: up, down and up again on both backends; models agree with them."""

from __future__ import annotations

import asyncio
import tomllib
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlalchemy.engine import Connection

from lidar_ips.errors import SchemaError
from lidar_ips.storage import migrate
from lidar_ips.storage.database import create_engine
from lidar_ips.storage.models import Base

ROOT = Path(__file__).resolve().parents[2]
TABLES = set(Base.metadata.tables)


def _tables(conn: Connection) -> set[str]:
    return set(inspect(conn).get_table_names()) - {"alembic_version"}


def _diff(conn: Connection) -> list[object]:
    ctx = MigrationContext.configure(conn, opts={"compare_type": True})
    return list(compare_metadata(ctx, Base.metadata))


def test_upgrade_downgrade_upgrade(database_url: str) -> None:
    async def run() -> list[set[str]]:
        engine = create_engine(database_url)
        seen = []
        try:
            for step in ("up", "down", "up"):
                if step == "up":
                    await migrate.upgrade(engine)
                else:
                    await migrate.downgrade(engine, "base")
                async with engine.connect() as conn:
                    seen.append(await conn.run_sync(_tables))
            assert await migrate.current_revision(engine) == migrate.head_revision()
        finally:
            await engine.dispose()
        return seen

    up, down, up_again = asyncio.run(run())
    assert up == TABLES
    assert down == set()
    assert up_again == TABLES


def test_models_and_migrations_agree(database_url: str) -> None:
    async def run() -> list[object]:
        engine = create_engine(database_url)
        try:
            await migrate.upgrade(engine)
            async with engine.connect() as conn:
                return await conn.run_sync(_diff)
        finally:
            await engine.dispose()

    assert asyncio.run(run()) == []


def test_prepare_creates_an_empty_database_and_accepts_it_again(database_url: str) -> None:
    async def run() -> tuple[str, str]:
        engine = create_engine(database_url)
        try:
            await migrate.prepare(engine)
            first, _ = await migrate.schema_state(engine)
            await migrate.prepare(engine, create=False)
            second, _ = await migrate.schema_state(engine)
            return first, second
        finally:
            await engine.dispose()

    assert asyncio.run(run()) == ("current", "current")


def test_prepare_refuses_a_newer_schema(database_url: str) -> None:
    async def run() -> None:
        engine = create_engine(database_url)
        try:
            await migrate.upgrade(engine)
            async with engine.begin() as conn:
                await conn.execute(text("UPDATE alembic_version SET version_num = 'f00dcafe'"))
            assert (await migrate.schema_state(engine))[0] == "newer"
            await migrate.prepare(engine)
        finally:
            await engine.dispose()

    with pytest.raises(SchemaError, match="newer than this lidar-ips"):
        asyncio.run(run())


def test_prepare_refuses_tables_without_a_revision(database_url: str) -> None:
    async def run() -> None:
        engine = create_engine(database_url)
        try:
            async with engine.begin() as conn:
                await conn.execute(text("CREATE TABLE sites (id INTEGER PRIMARY KEY)"))
            await migrate.prepare(engine)
        finally:
            await engine.dispose()

    with pytest.raises(SchemaError, match=r"older than this lidar-ips.*lidar-ips db upgrade"):
        asyncio.run(run())


def test_prepare_without_create_names_the_command(tmp_path: Path) -> None:
    async def run() -> None:
        engine = create_engine(f"sqlite:///{tmp_path / 'x.db'}")
        try:
            await migrate.prepare(engine, create=False)
        finally:
            await engine.dispose()

    with pytest.raises(SchemaError, match="lidar-ips db upgrade"):
        asyncio.run(run())


def test_the_package_finds_the_repository_migrations() -> None:
    # One copy: the package's migrations folder resolves to the repository's.
    assert migrate.MIGRATIONS_DIR.resolve() == (ROOT / "migrations").resolve()
    assert (migrate.MIGRATIONS_DIR / "env.py").is_file()


def test_package_data_ships_every_migration_file() -> None:
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"
    ]["lidar_ips"]
    package = ROOT / "server" / "lidar_ips"
    shipped = {p.resolve() for g in globs for p in package.glob(g)}
    wanted = {
        p.resolve()
        for p in (ROOT / "migrations").rglob("*")
        if p.is_file() and p.suffix in (".py", ".ini", ".mako") and "__pycache__" not in p.parts
    }
    assert wanted and wanted <= shipped
