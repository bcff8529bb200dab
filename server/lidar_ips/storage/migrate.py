"""Alembic, driven from code: upgrade, downgrade, current revision, the schema check at start.

Where the migrations live: ``migrations/`` at the repository root (``alembic.ini``,
``env.py``, ``versions/``) is the one copy. ``lidar_ips/storage/migrations`` is a symbolic
link to it, so the package finds it in a checkout and in an editable install, and
``pip install .`` copies the files themselves into the wheel (package data in
``pyproject.toml``; the Dockerfile copies ``migrations/`` beside ``server/``). The
configuration is built here, not read from ``alembic.ini``, so nothing depends on the
working directory.

Every call takes an :class:`AsyncEngine` and runs Alembic inside one of its connections
(``connection.run_sync``), in one transaction: on PostgreSQL a failed migration leaves the
schema as it was.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect
from sqlalchemy.engine import Connection
from sqlalchemy.ext.asyncio import AsyncEngine

from lidar_ips.errors import SchemaError

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
"""The Alembic script directory (``env.py``, ``versions/``): the link, or the wheel's copy."""

SchemaState = Literal["empty", "current", "older", "newer"]


def alembic_config() -> Config:
    """An Alembic configuration for our migrations, independent of the working directory."""
    if not (MIGRATIONS_DIR / "env.py").is_file():
        raise SchemaError(f"the database migrations are missing from {MIGRATIONS_DIR}")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def head_revision() -> str:
    """The newest migration of this code."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:  # pragma: no cover - the initial migration ships with the package
        raise SchemaError("no database migrations found")
    return head


def _with_connection(fn: Callable[[Config], None]) -> Callable[[Connection], None]:
    def run(connection: Connection) -> None:
        cfg = alembic_config()
        cfg.attributes["connection"] = connection
        fn(cfg)

    return run


async def upgrade(engine: AsyncEngine, revision: str = "head") -> None:
    """Apply migrations up to ``revision``."""
    async with engine.begin() as conn:
        await conn.run_sync(_with_connection(lambda cfg: command.upgrade(cfg, revision)))


async def downgrade(engine: AsyncEngine, revision: str) -> None:
    """Revert migrations down to ``revision`` (``base``: an empty database)."""
    async with engine.begin() as conn:
        await conn.run_sync(_with_connection(lambda cfg: command.downgrade(cfg, revision)))


def _current(connection: Connection) -> tuple[str | None, bool]:
    rev = MigrationContext.configure(connection).get_current_revision()
    tables = set(inspect(connection).get_table_names()) - {"alembic_version"}
    return rev, bool(tables)


async def current_revision(engine: AsyncEngine) -> str | None:
    """The database's revision, or None when no migration was ever applied."""
    async with engine.connect() as conn:
        rev, _ = await conn.run_sync(_current)
    return rev


async def schema_state(engine: AsyncEngine) -> tuple[SchemaState, str | None]:
    """Where the database stands against this code, and its revision.

    ``empty``: no tables at all; ``current``: at the head; ``older``: a known earlier
    revision; ``newer``: a revision this code does not know (a newer lidar-ips wrote it).
    A database with tables but no revision is reported as ``older`` (revision None).
    """
    async with engine.connect() as conn:
        rev, has_tables = await conn.run_sync(_current)
    if rev is None:
        return ("older" if has_tables else "empty"), None
    if rev == head_revision():
        return "current", rev
    script = ScriptDirectory.from_config(alembic_config())
    known = {s.revision for s in script.walk_revisions()}
    return ("older" if rev in known else "newer"), rev


async def prepare(engine: AsyncEngine, *, create: bool = True) -> None:
    """Make sure the schema is this code's: create an empty database, refuse any other.

    ``serve`` and ``demo`` call this at start. Raises :class:`SchemaError` saying what to run
    for a database that is older or newer than the code.
    """
    state, rev = await schema_state(engine)
    if state == "current":
        return
    if state == "empty" and create:
        await upgrade(engine)
        return
    if state == "empty":
        raise SchemaError("the database is empty: run 'lidar-ips db upgrade'")
    if state == "older":
        at = "no revision" if rev is None else f"revision {rev}"
        raise SchemaError(
            f"the database schema ({at}) is older than this lidar-ips ({head_revision()}): "
            "back it up, then run 'lidar-ips db upgrade'"
        )
    raise SchemaError(
        f"the database schema (revision {rev}) is newer than this lidar-ips "
        f"({head_revision()}): run a newer lidar-ips, or 'lidar-ips db downgrade "
        f"{head_revision()}' with the newer one"
    )
